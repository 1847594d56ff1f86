# How experts/StackCube-v1 was made (DEMOS and RUN: any folders). docs: RL experts
dpr-data collect-demos --task StackCube-v1 --num-trajectories 600 --out DEMOS --no-cameras --workers 2 --action-noise 0.05 --action-noise-rho 0.7
dpr-train rl --task StackCube-v1 --demos DEMOS/StackCube-v1 --out RUN --algo dapg --max-episode-steps 200 --total-env-steps 3000000 --steps-per-iteration 4000 --workers 2 --eval-every 10 --eval-episodes 50 --eval-workers 2 --seed 0 --init-log-std -2 --policy-activation relu --value-warmup 5 --policy-lr 1e-4 --demo-resets 0.5 --demo-reset-mode uniform --demo-decay 0.99
python pipelines/recipes/ship_expert.py RUN                                   # -> experts/StackCube-v1
dpr-train eval --policy experts/StackCube-v1 --episodes 100 --eval-seed 1 --out experts/StackCube-v1/eval-heldout-seed1.json

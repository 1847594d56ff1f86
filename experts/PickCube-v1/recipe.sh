# How experts/PickCube-v1 was made (DEMOS and RUN: any folders). docs: RL experts
dpr-data collect-demos --task PickCube-v1 --num-trajectories 100 --out DEMOS --workers 2
dpr-train rl --task PickCube-v1 --demos DEMOS/PickCube-v1 --out RUN --algo dapg --max-episode-steps 100 --total-env-steps 3000000 --steps-per-iteration 4000 --workers 2 --eval-every 10 --eval-episodes 50 --seed 0 --init-log-std -2
python pipelines/recipes/ship_expert.py RUN                                   # -> experts/PickCube-v1
dpr-train eval --policy experts/PickCube-v1 --episodes 100 --eval-seed 1 --out experts/PickCube-v1/eval-heldout-seed1.json

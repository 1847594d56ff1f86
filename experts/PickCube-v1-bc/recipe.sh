# How experts/PickCube-v1-bc was made (DEMOS, RUN, OUT: any folders). docs: BC and evaluation
dpr-data collect-demos --task PickCube-v1 --expert rl:experts/PickCube-v1 --num-trajectories 1000 --image-size 64 --max-episode-steps 50 --out DEMOS --workers 2 --seed 0
dpr-train bc --demos DEMOS/PickCube-v1 --out RUN --epochs 17 --eval-every 6 --episodes 30 --workers 2 --end-at-success --save-videos 2 --num-workers 1 --seed 0
python pipelines/recipes/ship_expert.py RUN                                   # -> experts/PickCube-v1-bc
dpr-train eval --policy experts/PickCube-v1-bc --episodes 100 --eval-seed 1 --workers 2 --end-at-success --out experts/PickCube-v1-bc/eval-heldout-seed1.json
dpr-train eval --policy experts/PickCube-v1-bc --episodes 50 --seeds train --workers 2 --end-at-success --out experts/PickCube-v1-bc/eval-train-seeds.json
dpr-data collect-demos --task PickCube-v1 --expert policy:experts/PickCube-v1-bc --image-size 64 --max-episode-steps 50 --num-trajectories 10 --out OUT

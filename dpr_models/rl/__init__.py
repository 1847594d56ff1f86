"""State-based experts for the rigid tasks' demos (`dpr-train rl --algo dapg|ppo|rlpd|sac`), after mjrl's layout.

config.py (options; what a --resume may change), envs.py (CPU env processes / GPU env batches), demos.py (demo
replay to states), networks.py (Gaussian MLP policy, value, twin Q, observation normaliser), learner.py (what every
learner has; the BC warm start), ppo.py (PPO and its rollout) with dapg.py (what DAPG adds: the demo term), sac.py
(SAC and its rollout) with rlpd.py (what RLPD adds: demo batches), curriculum.py (reverse curriculum of demo
starts), train.py (the loop), run.py (the run folder), evaluate.py, expert.py (collect-demos' `rl:RUN`).
"""

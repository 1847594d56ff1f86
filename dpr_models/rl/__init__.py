"""State-based experts for the rigid tasks' demos: DAPG (PPO + demo term) and RLPD (SAC + demo batches).

config.py (options), envs.py (CPU env processes / GPU env batches), demos.py (demo replay to states),
networks.py (Gaussian MLP policy, value, twin Q, observation normaliser), ppo.py (what DAPG adds to PPO),
sac.py (RLPD's demo-mixed SAC), train.py (the loop, run folder, resume), evaluate.py, expert.py (collect-demos).
"""

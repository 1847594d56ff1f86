"""PPO's generalised advantage estimate on a batch worked by hand, with an episode ending mid-batch. No simulator."""

from __future__ import annotations

import torch

from dpr_models.rl.ppo import Batch, gae


def _batch(rewards, values, dones, next_value) -> Batch:
    """T=3 steps of N=2 envs, given per env (rows) and transposed to (T, N)."""
    t = lambda x: torch.tensor(x, dtype=torch.float32).T  # noqa: E731
    return Batch(obs=torch.zeros(3, 2, 1), actions=torch.zeros(3, 2, 1), logp=torch.zeros(3, 2), values=t(values),
                 rewards=t(rewards), dones=t(dones), next_value=torch.tensor(next_value))


def test_gae_matches_the_hand_computed_advantages_and_cuts_the_chain_where_an_episode_ended():
    # env 0 runs on past the batch; env 1's episode ends at t=1 (its reward there already holds gamma * V(final obs),
    # added by the rollout), and a new one starts at t=2.
    b = _batch(rewards=[[1.0, 0.0, 2.0], [1.0, 3.0, 1.0]], values=[[0.5, 1.0, 0.5], [1.0, 2.0, 4.0]],
               dones=[[0, 0, 0], [0, 1, 0]], next_value=[2.0, 2.0])
    adv, ret = gae(b, gamma=0.5, lam=0.5)  # gamma * lam = 0.25
    # env 0: delta_t = r_t + 0.5 V_{t+1} - V_t, V_3 = next_value 2
    #   t=2: 2 + 0.5*2 - 0.5 = 2.5                A_2 = 2.5
    #   t=1: 0 + 0.5*0.5 - 1 = -0.75              A_1 = -0.75 + 0.25*2.5 = -0.125
    #   t=0: 1 + 0.5*1 - 0.5 = 1                  A_0 = 1 + 0.25*(-0.125) = 0.96875
    # env 1:
    #   t=2: 1 + 0.5*2 - 4 = -2                   A_2 = -2
    #   t=1: done: 3 + 0 - 2 = 1                  A_1 = 1 (not + 0.25*A_2: the next step is another episode's)
    #   t=0: 1 + 0.5*2 - 1 = 1                    A_0 = 1 + 0.25*1 = 1.25
    torch.testing.assert_close(adv, torch.tensor([[0.96875, 1.25], [-0.125, 1.0], [2.5, -2.0]]))
    # the value targets: A + V
    torch.testing.assert_close(ret, torch.tensor([[1.46875, 2.25], [0.875, 3.0], [3.0, 2.0]]))


def test_gae_with_lambda_one_is_the_discounted_return_to_the_batchs_end():
    b = _batch(rewards=[[1.0, 0.0, 2.0], [1.0, 3.0, 1.0]], values=[[0.5, 1.0, 0.5], [1.0, 2.0, 4.0]],
               dones=[[0, 0, 0], [0, 1, 0]], next_value=[2.0, 2.0])
    _, ret = gae(b, gamma=0.5, lam=1.0)
    # env 0: R_0 = 1 + 0.5*0 + 0.25*2 + 0.125*2 = 1.75, R_1 = 0 + 0.5*2 + 0.25*2 = 1.5, R_2 = 2 + 0.5*2 = 3
    # env 1: R_1 = 3 (its episode ends there), R_0 = 1 + 0.5*3 = 2.5, R_2 = 1 + 0.5*2 = 2
    torch.testing.assert_close(ret, torch.tensor([[1.75, 2.5], [1.5, 3.0], [3.0, 2.0]]))

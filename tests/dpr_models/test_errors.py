"""Non-finite losses and weights stop a run in one line that names where, and what checkpoint is left intact."""

from __future__ import annotations

import pytest
import torch

from dpr_models.errors import NonFinite, check_finite_loss, check_finite_weights


def test_weights_that_went_non_finite_are_named_before_they_are_saved(tmp_path):
    net = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.ReLU(), torch.nn.Linear(4, 2))
    check_finite_weights(net, "run: epoch 0", tmp_path / "last")  # finite: nothing said
    with torch.no_grad():
        net[2].bias[1] = float("inf")
        net[0].weight[0, 0] = float("nan")
    with pytest.raises(NonFinite, match=r"^run: epoch 3: the weights became non-finite \(0\.weight and 1 more\); "
                                        r"stopped before saving them, no checkpoint was saved"):
        check_finite_weights(net, "run: epoch 3", tmp_path / "last")
    (tmp_path / "last").mkdir()
    with pytest.raises(NonFinite, match=f"{tmp_path / 'last'} is intact"):
        check_finite_weights(net, "run: epoch 3", tmp_path / "last")


@pytest.mark.parametrize("value", [float("nan"), float("inf"), -float("inf")])
def test_a_non_finite_loss_is_one_line(tmp_path, value):
    check_finite_loss(0.5, "run: step 1", tmp_path / "last")
    with pytest.raises(NonFinite, match=f"run: step 2: the train loss became {value}; stopped, no checkpoint"):
        check_finite_loss(value, "run: step 2", tmp_path / "last")

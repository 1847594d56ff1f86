"""cli_main: what a user can cause is one line, also when it was raised inside a DataLoader worker process."""

from __future__ import annotations

from dataclasses import dataclass

import pytest
import torch
from torch.utils.data import DataLoader, IterableDataset

from dpr_data.command import cli_main
from dpr_data.errors import DprDataError


class _Damaged(IterableDataset):
    def __iter__(self):
        yield torch.zeros(1)
        raise DprDataError("shards/train-000003.tar: sample 7 is cut (ends at byte 1024 of 2048)")


@dataclass(frozen=True)
class _Read:
    num_workers: int = 0


def _read(cmd: _Read) -> int:
    for _ in DataLoader(_Damaged(), batch_size=None, num_workers=cmd.num_workers):
        pass
    return 0


@pytest.mark.parametrize("workers", [0, 1])
def test_an_error_raised_in_a_loader_worker_is_its_own_one_line(capsys, workers):
    rc = cli_main("dpr-test", _Read, _read, argv=["--num-workers", str(workers)], errors=(DprDataError,),
                  interrupted="rerun")
    err = capsys.readouterr().err
    assert rc == 1
    assert err == "dpr-test: error: shards/train-000003.tar: sample 7 is cut (ends at byte 1024 of 2048)\n"

"""One training run's folder, as every trainer (pretrain, bc, rl) keeps it:

    RUN/config.json      the run's resolved options (written atomically)
    RUN/metrics.csv      one row per step / epoch / iteration; on --resume the rows the checkpoint already holds
                         are kept (rewritten atomically) and the ones after it dropped, as the resume redoes them
    RUN/tb/              the same rows as TensorBoard scalars
    RUN/checkpoints/     the trainer's checkpoints (dpr_models.checkpoint), `last` pointing at the newest

The resume guard is here too: --resume needs a checkpoint, a fresh start refuses a folder that holds one, and
neither reuses another kind of run's folder.
"""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Callable
from pathlib import Path

from dpr_data.shards.manifest import write_json_atomic

from .checkpoint import refuse_other_run


class RunFolder:
    """RUN's config, metrics and TensorBoard log for one trainer of `kind` (checkpoint.RUN_KINDS); `columns` are
    metrics.csv's, `tb_prefix` the scalars' group. Open it (`open_log`) on the process that writes (rank 0)."""

    def __init__(self, out: Path | str, kind: str, columns: tuple[str, ...], tb_prefix: str):
        self.out = Path(out)
        self.ckpts = self.out / "checkpoints"
        self.kind, self.columns, self.tb_prefix = kind, columns, tb_prefix
        self._file = self._writer = self._tb = None

    def guard(self, resume: bool) -> None:
        """Refuse, in one line, an --out of another kind of run, a --resume without a checkpoint, and a fresh
        start over a run that has one."""
        refuse_other_run(self.out, self.kind)
        if resume and not (self.ckpts / "last").exists():
            raise ValueError(f"{self.ckpts / 'last'}: no checkpoint to resume from")
        if not resume and (self.ckpts / "last").exists():
            raise ValueError(f"{self.out}: holds checkpoints; pass --resume to continue or choose another --out")

    def write_config(self, config: dict) -> None:
        self.out.mkdir(parents=True, exist_ok=True)
        write_json_atomic(self.out / "config.json", config)

    def open_log(self, keep: Callable[[dict], bool] | None = None) -> list[dict]:
        """Start metrics.csv and tb/: the existing rows for which `keep` holds stay (None: a fresh run, none stay),
        rewritten atomically before any is appended. Returns the rows kept."""
        self.out.mkdir(parents=True, exist_ok=True)
        path = self.out / "metrics.csv"
        kept = []
        if keep is not None and path.exists():
            with open(path, newline="") as f:
                kept = [r for r in csv.DictReader(f) if keep(r)]
        tmp = self.out / ".metrics.csv.tmp"
        with open(tmp, "w", newline="") as f:
            w = csv.DictWriter(f, self.columns)
            w.writeheader()
            w.writerows({k: r.get(k, "") for k in self.columns} for r in kept)
        os.replace(tmp, path)
        self._file = open(path, "a", newline="")
        self._writer = csv.DictWriter(self._file, self.columns)
        from torch.utils.tensorboard import SummaryWriter  # after the checks above: a bad resume leaves no tb/

        self._tb = SummaryWriter(str(self.out / "tb"))
        return kept

    def log(self, row: dict, x: int, x_key: str) -> None:
        """One metrics.csv row (a column the row lacks, or None, is empty), flushed, and its numbers but `x_key`
        (and NaN: a metric this row has none of) as TensorBoard scalars at x."""
        self._writer.writerow({k: "" if row.get(k) is None else row[k] for k in self.columns})
        self._file.flush()
        for k, v in row.items():
            if k != x_key and isinstance(v, (int, float)) and not (isinstance(v, float) and math.isnan(v)):
                self._tb.add_scalar(f"{self.tb_prefix}/{k}", v, x)

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._tb.close()
            self._file = self._writer = self._tb = None

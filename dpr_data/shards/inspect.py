"""`dpr-data inspect OUT`: a summary of a manifest (splits, samples, bytes, scenes, drops by reason)."""

from __future__ import annotations

import os
from collections import Counter

from .manifest import read_manifest


def human_size(n: float) -> str:
    """Bytes as B, KiB, MiB, ... with one decimal."""
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if n < 1024 or unit == "TiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    raise AssertionError


def summarize(out: str | os.PathLike) -> str:
    m = read_manifest(out)
    lines = [f"{out}: kind {m.kind}, format {m.format} v{m.format_version}, tool {m.tool_version}, "
             f"{'complete' if m.complete else 'NOT complete'}"]
    lines.append(f"{'split':<8}{'samples':>10}{'shards':>8}{'bytes':>12}")
    for split, rec in m.splits.items():
        lines.append(f"{split:<8}{rec.num_samples:>10}{len(rec.shards):>8}{human_size(rec.num_bytes):>12}")
    extra = m.model_extra or {}
    if "task" in extra:
        lines.append(f"task {extra['task']}: {extra.get('trajectories')} trajectories ({extra.get('successes')} "
                     f"successful) from {extra.get('attempts')} attempts of {extra.get('expert')} (success rate "
                     f"{extra.get('success_rate', 0):.0%}); control mode {extra.get('control_mode')}, action dim "
                     f"{extra.get('action_dim')}, episode limit {extra.get('max_episode_steps')}")
        cams = (f"cameras {', '.join(extra['cameras'])} at {extra.get('image_size')} px"
                f"{' with depth' if extra.get('depth') else ''}" if extra.get("cameras") else "no cameras (state only)")
        lines.append(f"{cams}; proprio groups "
                     + ", ".join(f"{g['name']}({g['stop'] - g['start']})" for g in extra.get("proprio_groups", [])))
    if m.scenes:
        status = Counter(s.status for s in m.scenes.values())
        drops = Counter()
        for s in m.scenes.values():
            drops.update(s.dropped)
        read = sum(s.frames_read for s in m.scenes.values())
        written = sum(s.frames_written for s in m.scenes.values())
        lines.append(f"scenes: {len(m.scenes)} ({', '.join(f'{v} {k}' for k, v in sorted(status.items()))}); "
                     f"frames read {read}, written {written}")
        lines.append("dropped: " + (", ".join(f"{k} {v}" for k, v in sorted(drops.items())) or "none"))
        for sid, s in m.scenes.items():
            if s.status == "error":
                lines.append(f"error {sid}: {s.error}")
    for sid, why in m.skipped.items():
        lines.append(f"skipped {sid}: {why}")
    return "\n".join(lines)

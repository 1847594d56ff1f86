"""Imported once by the forkserver that forks simulator workers (engines.local.SIMULATOR): ManiSkill's tasks,
and torch with them, under the environment runtime.prepare() sets, so each worker forked afterwards starts
without importing them again."""

from .runtime import prepare

prepare()

import mani_skill.envs  # noqa: E402, F401  (registers the tasks)

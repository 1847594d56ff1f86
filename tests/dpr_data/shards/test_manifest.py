"""dpr_data/shards/manifest.py: when two builds' options are the same build (the resume and refusal of an OUT)."""

from __future__ import annotations

import pytest

from dpr_data.errors import OutputError
from dpr_data.shards.manifest import Manifest, config_diff, refuse_other_build, same_build


def demos(expert: str, **more) -> Manifest:
    return Manifest(kind="maniskill-demos", config={"task": "PickCube-v1", "expert": expert, **more})


def test_an_rl_expert_named_by_an_earlier_prefix_is_the_same_build():
    """Demos collected with --expert dapg:RUN (or rlpd:RUN) resume under rl:RUN: the loaders are one."""
    for old in ("dapg:experts/PickCube-v1", "rlpd:experts/PickCube-v1", "rl:experts/PickCube-v1"):
        assert same_build(demos(old), "maniskill-demos", demos("rl:experts/PickCube-v1").config), old
        refuse_other_build("OUT", demos(old), "maniskill-demos", demos("rl:experts/PickCube-v1").config)
    # another run, another expert kind, other options or another kind of build: not the same build
    rl = demos("rl:experts/PickCube-v1").config
    assert not same_build(demos("dapg:experts/StackCube-v1"), "maniskill-demos", rl)
    assert not same_build(demos("policy:experts/PickCube-v1"), "maniskill-demos", rl)
    assert not same_build(demos("dapg:experts/PickCube-v1", seed=1), "maniskill-demos", rl)
    assert not same_build(demos("rl:experts/PickCube-v1"), "scannet", rl)
    assert not same_build(None, "maniskill-demos", rl)
    with pytest.raises(OutputError, match=r"OUT: built with other options \(expert: 'dapg:experts/StackCube-v1' -> "
                                          r"'rl:experts/PickCube-v1'\); pass --overwrite"):
        refuse_other_build("OUT", demos("dapg:experts/StackCube-v1"), "maniskill-demos", rl)
    assert config_diff(demos("dapg:a", seed=1).config, demos("rl:a", seed=2).config) == "seed: 1 -> 2"


def test_an_output_on_a_store_built_with_an_earlier_prefix_resumes_and_is_not_replaced(tmp_path, monkeypatch):
    """The same on a store (memory://): its build and the local work copy made under dapg:RUN are kept for a rerun
    under rl:RUN (no replacing the store's build, no throwing the work copy away); other options still refuse."""
    import fsspec

    from dpr_data.shards.manifest import MANIFEST_NAME, write_manifest
    from dpr_data.shards.remote import RemoteOutput

    monkeypatch.setenv("DPR_WORK_DIR", str(tmp_path / "work"))
    url = "memory://dpr-test-aliases/demos"
    old = demos("dapg:experts/PickCube-v1")
    remote = RemoteOutput(url)
    remote.work.mkdir(parents=True)
    write_manifest(remote.work, old)  # the local copy of the build
    fsspec.filesystem("memory").pipe_file(f"/dpr-test-aliases/demos/{MANIFEST_NAME}",
                                          (remote.work / MANIFEST_NAME).read_bytes())  # and the store's
    remote.preflight("maniskill-demos", demos("rl:experts/PickCube-v1").config, overwrite=False)
    assert (remote.work / MANIFEST_NAME).exists() and not remote._ledger().get("replace")
    with pytest.raises(OutputError, match="built with other options"):
        remote.preflight("maniskill-demos", demos("rl:experts/StackCube-v1").config, overwrite=False)

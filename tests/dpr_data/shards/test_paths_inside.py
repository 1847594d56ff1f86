"""Every path read from a manifest, an index, a card or a publish ledger must name a file inside its build: a
crafted one (`..`, absolute, a URL) is refused in one line by every command that reads it, and nothing outside the
build is read, written or removed."""

from __future__ import annotations

import json
import shutil

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from dpr_data.cli import main
from dpr_data.errors import DprDataError

BAD = ["../outside.tar", "train/../../outside.tar", "{abs}", "s3://bucket/outside.tar", "train//x.tar", "./train/x.tar"]


@pytest.fixture
def build(shards_skip2, tmp_path):
    out = shutil.copytree(shards_skip2, tmp_path / "build")
    (tmp_path / "outside.tar").write_bytes(b"a file beside the build that no command may touch")
    return out


def set_first_shard_path(out, path: str) -> None:
    m = json.loads((out / "manifest.json").read_text())
    m["splits"]["train"]["shards"][0]["path"] = path
    (out / "manifest.json").write_text(json.dumps(m))


def one_error_line(capsys) -> str:
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1 and "Traceback" not in err[0], err
    return err[0]


@pytest.mark.parametrize("bad", BAD)
def test_a_manifest_path_outside_the_build_is_refused_by_every_command(build, tmp_path, capsys, bad):
    from dpr_data.loaders import pretrain_loader, ray_dataset

    bad = bad.format(abs=tmp_path / "outside.tar")
    set_first_shard_path(build, bad)
    before = (tmp_path / "outside.tar").read_bytes()
    for argv in (["verify", str(build)], ["inspect", str(build)], ["publish", str(build), str(tmp_path / "dest")],
                 ["card", str(build)], ["bench-loader", str(build), "--batches", "2"]):
        assert main(argv) == 1, argv
        line = one_error_line(capsys)
        assert "invalid field 'splits.train.shards.0.path'" in line and "not a path inside the build" in line, line
    for read in (lambda: pretrain_loader(build, "train", batch_size=1, resolution=32), lambda: ray_dataset(build)):
        with pytest.raises(DprDataError, match="not a path inside the build"):
            read()
    assert (tmp_path / "outside.tar").read_bytes() == before and not (tmp_path / "dest").exists()
    assert not (build / "README.md").exists()


def test_an_index_row_naming_another_shard_is_refused_by_the_pair_loader(build):
    from dpr_data.loaders import pair_loader

    table = pq.read_table(build / "index.parquet")
    shards = table.column("shard").to_pylist()
    for bad in ("../outside.tar", "val/scannet-val-000000.tar"):  # outside, and a shard of another split
        rows = [bad if i == 3 else s for i, s in enumerate(shards)]
        pq.write_table(table.set_column(table.column_names.index("shard"), "shard", pa.array(rows)),
                       build / "index.parquet")
        with pytest.raises(DprDataError, match=f"names shard '{bad}', which is not one of split 'train'"):
            pair_loader(build, "train", batch_size=1, resolution=32)


def test_a_card_image_outside_the_build_is_not_published(build, tmp_path):
    from dpr_data.cards.publish import files_to_publish
    from dpr_data.errors import PublishError

    (build / "README.md").write_text("# a card\n\n![samples](../outside.tar)\n")
    with pytest.raises(PublishError, match=r"links the image '\.\./outside\.tar', which is not a path inside"):
        files_to_publish(build)


def test_a_publish_ledger_naming_files_outside_the_store_is_refused(tmp_path, monkeypatch):
    from dpr_data.errors import OutputError
    from dpr_data.shards.remote import RemoteOutput

    monkeypatch.setenv("DPR_WORK_DIR", str(tmp_path / "work"))
    out = RemoteOutput("memory://ledger-test/build")
    out.ledger_path.parent.mkdir(parents=True)
    outside = "../other-build/manifest.json"
    for key, value in (("files", {outside: "0" * 64}), ("sent", {outside: "0" * 64}), ("stale", [outside])):
        ledger = {"files": {}, "sent": {}, "stale": [], "done": False, key: value}  # each is removed by a publish
        out.ledger_path.write_text(json.dumps(ledger))
        with pytest.raises(OutputError, match=r"names '\.\./other-build/manifest\.json', not a path inside"):
            out._ledger()

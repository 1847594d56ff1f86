"""Sources and outputs on stores: build-scannet and convert-demos from and to memory://, file:// and s3:// URLs
(a local S3: moto's server, through s3fs), a .sens read by ranges, the publish killed and resumed, --overwrite on a
store, and bad URLs as one line."""

from __future__ import annotations

import http.server
import importlib.util
import json
import os
import subprocess
import sys
import threading
import uuid
from pathlib import Path

import fsspec
import numpy as np
import pytest

from dpr_data.errors import OutputError, SourceError
from dpr_data.maniskill.convert import ConvertDemosConfig, convert_demos
from dpr_data.scannet.build import build_scannet
from dpr_data.scannet.config import BuildScanNetConfig
from dpr_data.scannet.sens import SensReader
from dpr_data.shards.manifest import read_manifest
from dpr_data.shards.remote import RemoteOutput
from tests.conftest import MS3_FILE, tree_bytes


@pytest.fixture(autouse=True)
def work_dir(tmp_path, monkeypatch):
    """Each test's own local work folders for outputs on stores."""
    monkeypatch.setenv("DPR_WORK_DIR", str(tmp_path / "work"))
    return tmp_path / "work"


def build(src, out, **kw):
    kw.setdefault("frame_skip", 2)
    kw.setdefault("workers", 1)
    return build_scannet(BuildScanNetConfig(source=str(src), out=str(out), progress=False, **kw))


def remote_tree(url: str, hidden: bool = False) -> dict[str, bytes]:
    fs, root = fsspec.core.url_to_fs(url)
    root = root.rstrip("/")
    files = sorted(p for p in fs.find(root) if hidden or not any(part.startswith(".")
                                                               for part in p[len(root) + 1:].split("/")))
    return {p[len(root) + 1:]: fs.cat_file(p) for p in files}


def upload(local: Path, url: str) -> None:
    fs, root = fsspec.core.url_to_fs(url)
    for p in sorted(local.rglob("*")):
        if p.is_file():
            fs.pipe_file(f"{root.rstrip('/')}/{p.relative_to(local).as_posix()}", p.read_bytes())


def shards_and_index(tree: dict[str, bytes]) -> dict[str, bytes]:
    return {k: v for k, v in tree.items() if k != "manifest.json"}


def memory_url(what: str) -> str:
    return f"memory://dpr-test-{uuid.uuid4().hex[:8]}/{what}"


def test_output_on_a_store_equals_a_local_build_and_a_rerun_sends_nothing(sample_source, shards_skip2, monkeypatch):
    sent = []
    real_upload = RemoteOutput._upload
    monkeypatch.setattr(RemoteOutput, "_upload", lambda self, rel, *a: (sent.append(rel), real_upload(self, rel, *a)))
    url = memory_url("shards")
    report = build(sample_source, url)
    assert report.manifest.complete
    assert remote_tree(url) == tree_bytes(shards_skip2)  # manifest included: the options are the same
    assert not [k for k in remote_tree(url, hidden=True) if k.startswith(".") or "/." in k]  # no temporaries
    assert sorted(sent) == sorted(tree_bytes(shards_skip2)) and sent[-1] == "manifest.json"
    sent.clear()
    again = build(sample_source, url)
    assert again.up_to_date and sent == []  # nothing sent again
    fs, root = fsspec.core.url_to_fs(url)
    shard = next(k for k in remote_tree(url) if k.endswith(".tar"))
    fs.rm_file(f"{root}/{shard}")  # lost from the store since: sent again, and only it
    build(sample_source, url)
    assert sent == [shard] and remote_tree(url) == tree_bytes(shards_skip2)
    from dpr_data.loaders.root import ShardRoot  # the loaders take the URL as it is
    from dpr_data.shards.verify import verify

    assert ShardRoot(url).manifest() == read_manifest(shards_skip2)
    report = verify(url)
    assert report.ok and report.samples == sum(r.num_samples for r in read_manifest(shards_skip2).splits.values())


def test_sources_on_memory_and_file_urls(sample_source, shards_skip2, tmp_path):
    src = memory_url("scannet")
    upload(sample_source, src)
    out = tmp_path / "from-memory"
    build(src, out)  # one worker: a memory:// store lives in this process only
    assert shards_and_index(tree_bytes(out)) == shards_and_index(tree_bytes(shards_skip2))
    assert read_manifest(out).config["source"] == src.rstrip("/")
    assert read_manifest(out).splits == read_manifest(shards_skip2).splits

    out2 = tmp_path / "file-url"
    build(f"file://{sample_source}", f"file://{out2}")
    assert tree_bytes(out2) == tree_bytes(shards_skip2)  # file:// is the local folder itself


def test_a_sens_on_s3_is_read_by_ranges(sample_source, s3_bucket):
    sens = next(sample_source.rglob("*.sens"))
    url = f"s3://{s3_bucket}/{sens.name}"
    upload(sens.parent, f"s3://{s3_bucket}")
    with SensReader(sens) as local, SensReader(url) as remote:
        fetch, ranges = remote._f.cache.fetcher, []  # every range the file asks the store for (the header read)

        def counted(start, stop):
            ranges.append((start, stop))
            return fetch(start, stop)

        remote._f.cache.fetcher = counted
        picked = remote.index(frame_skip=10)
        assert [(e.index, e.color_offset, e.color_size) for e in picked] == \
               [(e.index, e.color_offset, e.color_size) for e in local.index(frame_skip=10)]
        for e in picked:
            assert remote.read(e) == local.read(e)
        asked = 96 * remote.header.num_frames + sum(e.color_size + e.depth_size for e in picked)
        fetched = sum(b - a for a, b in ranges)
        assert fetched == asked and len(ranges) == remote.header.num_frames + len(picked)
        assert fetched < sens.stat().st_size / 3


def test_build_from_and_to_s3_with_worker_processes(sample_source, shards_skip2, s3_bucket):
    src, out = f"s3://{s3_bucket}/scannet", f"s3://{s3_bucket}/shards"
    upload(sample_source, src)
    build(src, out, workers=2)  # each worker process reads its chunks from the store itself
    tree = remote_tree(out)
    assert shards_and_index(tree) == shards_and_index(tree_bytes(shards_skip2))
    r = _cli("verify", out)  # dpr-data verify of the URL, in a fresh process
    assert r.returncode == 0 and r.stdout.strip().endswith("OK"), r.stderr
    m = json.loads(tree["manifest.json"])
    assert m["complete"] and m["config"]["source"] == src


def test_convert_demos_from_and_to_s3(ms3_demos, s3_bucket):
    if not MS3_FILE.exists():
        pytest.skip(f"fixture missing: {MS3_FILE}")
    upload(MS3_FILE.parent, f"s3://{s3_bucket}/ms3")
    url, out = f"s3://{s3_bucket}/ms3/{MS3_FILE.name}", f"s3://{s3_bucket}/demos"
    m = convert_demos(ConvertDemosConfig(file=url, out=out, progress=False))
    tree, local = remote_tree(f"{out}/{m.task}"), tree_bytes(ms3_demos)
    assert sorted(tree) == sorted(local)
    assert [k for k in tree if tree[k] != local[k]] == ["index.parquet", "manifest.json"]  # they name the source
    import io

    import pyarrow.parquet as pq

    got_index, want_index = (pq.read_table(io.BytesIO(t["index.parquet"])) for t in (tree, local))
    assert got_index.drop(["source"]) == want_index.drop(["source"])
    assert all(s.startswith(f"{url}:traj_") for s in got_index["source"].to_pylist())
    got, want = json.loads(tree["manifest.json"]), json.loads(local["manifest.json"])
    assert got["config"]["file"] == url and got["splits"] == want["splits"]


def _dies_after(monkeypatch, cls, name: str, calls: int):
    """`cls.name` raises KeyboardInterrupt (the process killed) on its call number calls + 1."""
    real, done = getattr(cls, name), []

    def dying(self, *args, **kw):
        if len(done) == calls:
            raise KeyboardInterrupt
        done.append(args)
        return real(self, *args, **kw)

    monkeypatch.setattr(cls, name, dying)
    return lambda: monkeypatch.setattr(cls, name, real)


def test_a_publish_killed_while_sending_is_finished_by_a_rerun(sample_source, tmp_path, monkeypatch):
    url = memory_url("shards")
    restore = _dies_after(monkeypatch, RemoteOutput, "_upload", 2)
    with pytest.raises(KeyboardInterrupt):
        build(sample_source, url, shard_max_samples=2)
    assert "manifest.json" not in remote_tree(url)
    restore()
    build(sample_source, url, shard_max_samples=2)  # no --overwrite: the half-sent store is our publish under way
    build(sample_source, tmp_path / "local", shard_max_samples=2)
    assert remote_tree(url, hidden=True) == tree_bytes(tmp_path / "local")


def test_overwrite_on_a_store_and_a_publish_killed_midway(sample_source, tmp_path, monkeypatch):
    from fsspec.implementations.memory import MemoryFileSystem

    url = memory_url("shards")
    build(sample_source, url, shard_max_samples=2)  # build A: 5 train shards
    a = remote_tree(url)
    with pytest.raises(OutputError, match=r"built with other options \(frame_skip: 2 -> 4\); pass --overwrite"):
        build(sample_source, url, frame_skip=4, shard_max_samples=2)
    assert remote_tree(url) == a
    restore = _dies_after(monkeypatch, MemoryFileSystem, "mv", 2)  # killed after two files were moved into place
    with pytest.raises(KeyboardInterrupt):
        build(sample_source, url, frame_skip=4, shard_max_samples=2, overwrite=True)
    assert "manifest.json" not in remote_tree(url)  # no build claimed while the files are replaced
    restore()
    build(sample_source, url, frame_skip=4, shard_max_samples=2, overwrite=True)  # the rerun finishes the publish
    local = tmp_path / "b"
    build(sample_source, local, frame_skip=4, shard_max_samples=2)
    assert len([k for k in a if k.endswith(".tar")]) > len([k for k in tree_bytes(local) if k.endswith(".tar")])
    assert remote_tree(url, hidden=True) == tree_bytes(local)  # B exactly: no stale shard of A, no temporary


def test_a_store_with_other_files_is_refused_before_anything_is_built(sample_source, work_dir):
    url = memory_url("busy")
    fsspec.filesystem("memory").pipe_file(url[len("memory://"):] + "/notes.txt", b"mine")
    with pytest.raises(OutputError, match=r"not empty and holds no manifest\.json"):
        build(sample_source, url)
    assert remote_tree(url) == {"notes.txt": b"mine"}
    assert not any(work_dir.rglob("*.tar"))


def test_bad_sources(tmp_path, s3_bucket):
    with pytest.raises(SourceError, match=r"^memory://nowhere-\w+/scannet: source folder does not exist$"):
        build(f"memory://nowhere-{uuid.uuid4().hex[:6]}/scannet", tmp_path / "o")
    with pytest.raises(SourceError, match=rf"s3://{s3_bucket}/x\.sens: cannot open: not found"):
        SensReader(f"s3://{s3_bucket}/x.sens")


def _cli(*args, env=None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "dpr_data.cli", *args], capture_output=True, text=True,
                          env={**os.environ, **(env or {})}, timeout=180)


def _one_line(r: subprocess.CompletedProcess) -> str:
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode != 0 and len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    return lines[0]


@pytest.fixture
def read_only_http(tmp_path):
    """An HTTP server: a store fsspec reads, and cannot write."""
    (tmp_path / "www").mkdir()
    handler = lambda *a: http.server.SimpleHTTPRequestHandler(*a, directory=str(tmp_path / "www"))  # noqa: E731
    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=httpd.serve_forever, daemon=True).start()
    yield f"http://127.0.0.1:{httpd.server_address[1]}"
    httpd.shutdown()


def test_bad_urls_are_one_line(sample_source, s3_bucket, read_only_http, tmp_path):
    out = tmp_path / "out"
    line = _one_line(_cli("build-scannet", "s3://no-such-bucket-dpr/scannet", str(out), "--no-progress"))
    assert "error: s3://no-such-bucket-dpr/scannet: " in line and not out.exists()
    no_keys = {"AWS_ACCESS_KEY_ID": "", "AWS_SECRET_ACCESS_KEY": ""}
    line = _one_line(_cli("build-scannet", f"s3://{s3_bucket}/scannet", str(out), "--no-progress", env=no_keys))
    assert f"s3://{s3_bucket}/scannet" in line and "no credentials" in line
    line = _one_line(_cli("build-scannet", str(sample_source), f"{read_only_http}/shards", "--no-progress"))
    assert f"{read_only_http}/shards" in line and "cannot write" in line
    line = _one_line(_cli("build-scannet", str(sample_source), "nosuchproto://x/y", "--no-progress"))
    assert "nosuchproto://x/y" in line
    if importlib.util.find_spec("gcsfs") is None:
        line = _one_line(_cli("build-scannet", str(sample_source), "gs://bucket/shards", "--no-progress"))
        assert "gs://bucket/shards" in line and "gcsfs" in line
    line = _one_line(_cli("build-scannet", "memory://x/scannet", str(out), "--no-progress"))
    assert "memory://x/scannet: a memory:// store lives in this process only" in line


def test_an_overwrite_killed_midway_then_rerun_with_the_first_options_leaves_no_file_of_the_second(
        sample_source, tmp_path, monkeypatch):
    from fsspec.implementations.memory import MemoryFileSystem

    url = memory_url("shards")
    build(sample_source, url, frame_skip=4, shard_max_samples=2)  # X: fewer shards
    restore = _dies_after(monkeypatch, MemoryFileSystem, "mv", 5)  # Y's index and first train shards moved in
    with pytest.raises(KeyboardInterrupt):
        build(sample_source, url, frame_skip=2, shard_max_samples=2, overwrite=True)  # Y: more shards
    restore()
    build(sample_source, url, frame_skip=4, shard_max_samples=2)  # X again: our publish under way, no --overwrite
    build(sample_source, tmp_path / "x", frame_skip=4, shard_max_samples=2)
    assert remote_tree(url, hidden=True) == tree_bytes(tmp_path / "x")  # none of Y's extra shards, no temporary


def test_a_store_that_changed_since_the_build_began_is_not_replaced(sample_source, tmp_path):
    url = memory_url("shards")
    remote = RemoteOutput(url)
    build(sample_source, tmp_path / "other", frame_skip=4)
    upload(tmp_path / "other", url)  # another machine published a build of other options after our preflight
    remote.work.mkdir(parents=True)
    build(sample_source, remote.work)  # our build, complete in the work folder
    with pytest.raises(OutputError, match="now holds another build"):
        remote.publish()
    assert remote_tree(url) == tree_bytes(tmp_path / "other")


def test_a_scans_frame_headers_are_walked_once_per_build(sample_source, tmp_path, monkeypatch):
    from dpr_data.scannet import build as build_mod

    sens = next(sample_source.rglob("*.sens"))
    url = f"{memory_url('scan')}/{sens.name}"
    fs, path = fsspec.core.url_to_fs(url)
    fs.pipe_file(path, sens.read_bytes())
    with SensReader(sens) as r:
        want = r.index(1)
    walks = []
    real_walk = SensReader._walk
    monkeypatch.setattr(SensReader, "_walk", lambda self: (walks.append(1), real_walk(self))[1])
    cache = tmp_path / "staging" / "frames.npz"
    with SensReader(url) as r:
        first = build_mod._cached_index(r, cache)
    with SensReader(url) as r:  # a rerun: the saved headers, no walk
        again = build_mod._cached_index(r, cache)
    assert len(walks) == 1 and cache.is_file()
    for got in (first, again):
        assert [(e.index, e.timestamp_color, e.timestamp_depth, e.color_offset, e.color_size, e.depth_size)
                for e in got] == [(e.index, e.timestamp_color, e.timestamp_depth, e.color_offset, e.color_size,
                                   e.depth_size) for e in want]
        assert all((a.camera_to_world == b.camera_to_world).all() or not np.isfinite(b.camera_to_world).all()
                   for a, b in zip(got, want))
    fs.pipe_file(path, sens.read_bytes())  # the object replaced: walked again
    with SensReader(url) as r:
        build_mod._cached_index(r, cache)
    assert len(walks) == 2

"""Other engines read our shards: Ray Data (our helper, and read_webdataset's own decoder) and Hugging Face
`datasets` (the card's configs, streaming), on a real local Ray and local files, against our own decoding."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import webdataset as wds

from dpr_data.loaders import ray_dataset
from dpr_data.loaders.ray_data import split_urls
from dpr_data.shards.decode import decode_member


def ours(path, split) -> dict[str, dict]:
    """Every sample of the split, decoded member by member by dpr's decoders, by key."""
    return {s["__key__"]: {k: decode_member(k, v) for k, v in s.items() if not k.startswith("__")}
            for s in wds.WebDataset(split_urls(path, split), shardshuffle=False)}


def same(a, b) -> bool:
    if isinstance(a, dict):
        return a == b
    return np.asarray(a).dtype == np.asarray(b).dtype and np.array_equal(np.asarray(a), np.asarray(b))


@pytest.fixture(scope="module")
def zstd_build(zstd_skip2):
    return zstd_skip2


def test_ray_dataset_rows_equal_our_decoding(ray_local, shards_skip2, ms3_demos, zstd_build):
    for path in (shards_skip2, ms3_demos, zstd_build):
        ref = ours(path, "train")
        ds = ray_dataset(path, "train")
        rows = {r["__key__"]: r for r in ds.iter_rows()}
        assert ds.count() == len(ref) == len(rows) > 0
        for key, members in ref.items():
            got = rows[key]
            assert set(got) - {"__key__", "__url__"} == set(members)
            assert all(same(got[m], v) for m, v in members.items()), key


def test_read_webdatasets_own_decoder_keeps_depth_and_rgb(ray_local, shards_skip2):
    """The plain recipe, `ray.data.read_webdataset(folder)`: 16-bit depth exactly, RGB through PIL (a JPEG decoder
    other than ours: within a grey level on average)."""
    import ray.data

    ref = ours(shards_skip2, "train")
    rows = {r["__key__"]: r for r in ray.data.read_webdataset(str(shards_skip2 / "train")).iter_rows()}
    assert rows.keys() == ref.keys()
    for key, m in ref.items():
        assert rows[key]["depth.png"].dtype == np.uint16 and np.array_equal(rows[key]["depth.png"], m["depth.png"])
        diff = np.abs(rows[key]["jpg"].astype(int) - m["jpg"].astype(int))
        assert rows[key]["jpg"].shape == m["jpg"].shape and diff.mean() < 1.0, (key, diff.mean())
        assert rows[key]["json"] == m["json"]


def test_hugging_face_datasets_streams_a_build_through_its_cards_configs(shards_skip2, ms3_demos, zstd_build,
                                                                       tmp_path):
    """`load_dataset(<build with its card>, split=..., streaming=True)`, the snippet the cards print, run on local
    files: the split's samples in shard order, depth and proprio arrays exact, RGB within a grey level; a zstd
    build's depth.npy.zst too (datasets' webdataset reader undoes the .zst, then reads the .npy)."""
    import datasets

    from dpr_data.cards.card import write_card

    for k, src in enumerate((shards_skip2, ms3_demos, zstd_build)):
        build = tmp_path / str(k) / src.name
        shutil.copytree(src, build)
        write_card(build)
        ref = list(ours(build, "train").values())
        rows = list(datasets.load_dataset(str(build), split="train", streaming=True))
        assert len(rows) == len(ref) > 0
        for got, want in zip(rows, ref):
            assert set(got) == set(want)
            for m, v in want.items():
                g = got[m]
                if m == "jpg":
                    assert np.abs(np.asarray(g).astype(int) - v.astype(int)).mean() < 1.0
                elif m == "json":
                    assert (json.loads(g) if isinstance(g, str) else g) == v
                else:
                    assert same(np.asarray(g), v), m

"""Two-view crops, boxes, flips and depth pooling, on frames with known content; and the loader itself."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from dpr_data.loaders.pretrain import DepthPooler, ViewAugment, augment_view, pool_depth, pretrain_loader
from dpr_data.scannet.build import build_scannet
from dpr_data.scannet.config import BuildScanNetConfig
from tests.conftest import keep_sizes_in_manifest

GEOMETRY_ONLY = ViewAugment(blur_p=0, solarize_p=0, jitter_p=0, gray_p=0, flip_p=0.5)


def test_pooled_cells_are_the_mean_of_their_valid_pixels_around_the_encoders_cell_centres():
    """Cell i of a view of R px is centred on view pixel 32 i (continuous 32 i + 0.5) and spans 32 view pixels
    around it, clipped to the view: at 112 px, [0, 16.5), [16.5, 48.5), [48.5, 80.5), [80.5, 112)."""
    h, w, f, r = 56, 70, 4, 112
    depth = np.tile(np.linspace(0.5, 3.0, w, dtype=np.float32), (h, 1))  # a ramp
    depth[::3, ::2] = 0  # invalid pixels
    depth[:8, :10] = 0  # a whole cell invalid
    pooled, valid = pool_depth(depth, r)
    edges = [(0, 16.5), (16.5, 48.5), (48.5, 80.5), (80.5, 112)]
    rows = [(int(np.floor(a / r * h + 0.5)), int(np.floor(b / r * h + 0.5))) for a, b in edges]
    cols = [(int(np.floor(a / r * w + 0.5)), int(np.floor(b / r * w + 0.5))) for a, b in edges]
    assert pooled.shape == (f, f)
    for i in range(f):
        for j in range(f):
            cell = depth[rows[i][0]:rows[i][1], cols[j][0]:cols[j][1]]
            if (cell > 0).any():
                assert valid[i, j] and pooled[i, j] == pytest.approx(cell[cell > 0].mean(), rel=1e-6)
            else:
                assert not valid[i, j] and pooled[i, j] == 0
    assert not valid[0, 0]


def test_rgb_and_depth_share_the_crop_and_flip():
    h, w = 240, 320
    xs = np.tile(np.arange(w, dtype=np.float32), (h, 1))
    rgb = np.stack([(xs * 255 / (w - 1)), np.zeros_like(xs), np.zeros_like(xs)], -1).round().astype(np.uint8)
    depth = 1.0 + xs / w  # metres, encodes the source x too
    rng = np.random.default_rng(0)
    flips = 0
    for _ in range(20):
        v = augment_view(rgb, depth, GEOMETRY_ONLY, 112, rng)
        x0, y0, x1, y1 = v["coords"]
        flipped = x0 > x1
        flips += flipped
        red = v["view"][0] * 0.229 + 0.485  # un-normalise the red channel: source x / (w - 1)
        left, right = red[:, 0].mean(), red[:, -1].mean()
        assert (left > right) == flipped
        assert left == pytest.approx(min(x0, x1) if not flipped else max(x0, x1), abs=0.03)
        d = v["depth"][0]  # pooled depth runs the same way as the colour
        assert (d[:, 0].mean() > d[:, -1].mean()) == flipped
        for j in range(4):  # each depth cell holds what the colour of the same cell window shows
            window = red[:, max(0, 32 * j - 16):min(112, 32 * j + 16)]
            assert d[:, j].mean() - 1.0 == pytest.approx(window.mean(), abs=0.02)
        assert v["depth"].shape == (1, 4, 4) and v["depth_valid"].all()
    assert 3 < flips < 17


@pytest.fixture(scope="module")
def shards(sample_source, tmp_path_factory):
    out = tmp_path_factory.mktemp("pre") / "out"
    build_scannet(BuildScanNetConfig(source=sample_source, out=out, frame_skip=1, shard_max_samples=7, workers=1,
                                     progress=False))
    return out


def keys(loader):
    return [k for b in loader for k in b["key"]]


def test_batches_shapes_and_16_bit_depth(shards):
    L = pretrain_loader(shards, "train", batch_size=4, resolution=64, seed=0)
    b = next(iter(L))
    assert b["view1"].shape == (4, 3, 64, 64) and b["coords2"].shape == (4, 4)
    assert b["depth1"].shape == (4, 1, 2, 2) and b["depth_valid1"].dtype == torch.bool
    assert b["depth1"].max() > 0.3  # metres from 16-bit millimetres: an 8-bit decode could not exceed 0.255


def test_same_seed_same_batches_and_workers_do_not_change_the_epoch(shards):
    a = keys(pretrain_loader(shards, "train", batch_size=3, resolution=32, seed=5))
    b = keys(pretrain_loader(shards, "train", batch_size=3, resolution=32, seed=5))
    assert a == b and len(a) == 21  # 21 train frames: 7 batches of 3
    x, y = (next(iter(pretrain_loader(shards, "train", batch_size=3, resolution=32, seed=5))) for _ in range(2))
    for k in ("view1", "view2", "coords1", "depth2", "depth_valid1"):
        torch.testing.assert_close(x[k], y[k], rtol=0, atol=0)  # the same tensors, not only the same frames
    c = keys(pretrain_loader(shards, "train", batch_size=3, resolution=32, seed=5, num_workers=2))
    assert len(c) == 18 and len(set(c)) == 18  # 11 + 10 samples per worker: 3 + 3 whole batches


@pytest.mark.parametrize("workers", [0, 2])
def test_resume_mid_epoch_continues_exactly(shards, workers):
    ref = pretrain_loader(shards, "train", batch_size=2, resolution=32, seed=1, num_workers=workers)
    full = [b["key"] for b in ref]
    L = pretrain_loader(shards, "train", batch_size=2, resolution=32, seed=1, num_workers=workers)
    it = iter(L)
    first = [next(it)["key"] for _ in range(3)]
    state = L.state_dict()
    L2 = pretrain_loader(shards, "train", batch_size=2, resolution=32, seed=1, num_workers=workers)
    L2.load_state_dict(state)
    rest = [b["key"] for b in L2]
    assert first + rest == full
    other = pretrain_loader(shards, "train", batch_size=2, resolution=32, seed=1, num_workers=1)
    with pytest.raises(ValueError, match="mid-epoch with num_workers"):
        other.load_state_dict(state)  # which samples were seen depends on the worker split


def test_a_mid_epoch_state_of_an_earlier_stream_resumes_with_a_warning(shards, caplog):
    L = pretrain_loader(shards, "train", batch_size=2, resolution=32, seed=1)
    state = {k: v for k, v in L.state_dict().items() if k != "stream"}  # as the stream before version 2 saved it
    assert L.state_dict()["stream"] == 2
    L.load_state_dict({**state, "batches_done": 2})
    assert "earlier version of the stream" in caplog.text and L.batches_done == 2
    caplog.clear()
    L.load_state_dict(state)  # at an epoch boundary: nothing differs
    assert "earlier version" not in caplog.text


def corrupt_copy(shards, dst, index: int, jpg) -> tuple:
    """A copy of the build whose first train shard has sample `index`'s jpg replaced by jpg(old bytes)."""
    import shutil

    from dpr_data.shards.writer import TarFileWriter, iter_tar_samples

    shutil.copytree(shards, dst)
    shard = dst / "train" / "scannet-train-000000.tar"
    samples = list(iter_tar_samples(shard))
    w = TarFileWriter(shard)
    for i, (k, m) in enumerate(samples):
        w.add(k, {**m, "jpg": jpg(m["jpg"])} if i == index else m)
    w.close()
    keep_sizes_in_manifest(dst)
    return dst, samples[index][0]


def test_a_corrupt_sample_is_skipped_and_counted(shards, tmp_path):
    out, bad = corrupt_copy(shards, tmp_path / "o", 2, lambda b: b"not a jpeg")
    for workers in (0, 2):
        L = pretrain_loader(out, "train", batch_size=3, resolution=32, seed=0, shuffle=False, num_workers=workers)
        got = keys(L)
        assert bad not in got and len(got) == 3 * len(L)  # made up for by reading on (21 samples: 7 or 6 batches)
        assert L.errors >= 1  # counted across worker processes too
    with pytest.raises(Exception, match="undecodable jpg"):
        keys(pretrain_loader(out, "train", batch_size=3, resolution=32, seed=0, shuffle=False, on_error="raise"))


def test_device_augment_equals_the_loader_path(shards):
    from dpr_data.loaders.augment import PhotometricAugment

    a = next(iter(pretrain_loader(shards, "train", batch_size=6, resolution=64, seed=2, shuffle=False)))
    b = next(iter(pretrain_loader(shards, "train", batch_size=6, resolution=64, seed=2, shuffle=False, augment="device")))
    assert b["view1"].dtype == torch.uint8 and b["aug1"].shape == (6, 10)
    torch.testing.assert_close(b["coords1"], a["coords1"])
    torch.testing.assert_close(b["depth2"], a["depth2"])
    b = PhotometricAugment()(b)
    for k in ("view1", "view2"):
        assert b[k].dtype == torch.float32
        levels = (b[k] - a[k]).abs() * 0.229 * 255  # in grey levels (the smallest std)
        assert levels.mean() < 1.0 and levels.max() < 8  # float32 torch vs the loader's uint8 steps


@pytest.mark.parametrize("color", ["twist", "hsv"])
@pytest.mark.parametrize("step", ["brightness", "contrast", "saturation", "hue", "gray", "blur", "solarize", "all"])
def test_uint8_photometric_steps_match_the_float_reference(step, color):
    from dpr_data.loaders.augment import photometric
    from dpr_data.loaders.pretrain import photometric_u8

    yy, xx = np.mgrid[:64, :64]  # saturated colours everywhere, edges for the blur
    img = np.stack([128 + 120 * np.sin(xx / 5), 128 + 120 * np.cos(yy / 7), 128 + 110 * np.sin((xx + yy) / 9)], -1)
    img = img.round().astype(np.uint8)
    #                jitter  b     c    s    h     gray blur sigma sol
    p = {"brightness": [1, 1.35, 1.0, 1.0, 0.0, 0, 0, 1.0, 0], "contrast": [1, 1.0, 0.65, 1.0, 0.0, 0, 0, 1.0, 0],
         "saturation": [1, 1.0, 1.0, 1.2, 0.0, 0, 0, 1.0, 0], "hue": [1, 1.0, 1.0, 1.0, 0.09, 0, 0, 1.0, 0],
         "gray": [0, 1, 1, 1, 0, 1, 0, 1.0, 0], "blur": [0, 1, 1, 1, 0, 0, 1, 1.7, 0],
         "solarize": [0, 1, 1, 1, 0, 0, 0, 1.0, 1], "all": [1, 0.8, 1.3, 0.85, -0.07, 0, 1, 0.9, 1]}[step]
    p = np.array(p + [color == "hsv"], np.float32)
    ours = photometric_u8(img, p)
    ref = photometric(torch.from_numpy(img.transpose(2, 0, 1).copy())[None], torch.from_numpy(p)[None])[0].numpy()
    err = np.abs(ours - ref) * 0.229 * 255  # grey levels; uint8 HSV round trips cost about half a level
    plain = photometric_u8(img, np.array([0, 1, 1, 1, 0, 0, 0, 1, 0, 0], np.float32))
    effect = np.abs(plain - ref) * 0.229 * 255  # what the step itself changes
    assert err.mean() < 1.0 and np.percentile(err, 99) < 8 and err.mean() < effect.mean() / 4, \
        (err.mean(), np.percentile(err, 99), effect.mean())
    if color == "twist":  # one rounding in all: tighter than the HSV chain's
        assert err.mean() < 0.4 and np.percentile(err, 99) < 1.5, (err.mean(), np.percentile(err, 99))


def test_the_twist_colour_jitter_is_torchvisions_without_hue_and_turns_hue_the_same_way():
    """Brightness, contrast and saturation through one matrix are torchvision's formulas where nothing clips; hue
    rotates colours in the direction HSV's hue does (red -> yellow -> green for a positive shift) and keeps grey."""
    import torchvision.transforms.v2.functional as TF

    from dpr_data.loaders.pretrain import _twist

    rng = np.random.default_rng(0)
    img = rng.integers(60, 190, (32, 32, 3), dtype=np.uint8)  # mid-range: factors of 1 +- 0.3 never clip
    t = torch.from_numpy(img.transpose(2, 0, 1).copy())
    ref = TF.adjust_saturation(TF.adjust_contrast(TF.adjust_brightness(t.float() / 255, 1.2), 0.8), 1.15)
    ours = _twist(img, 1.2, 0.8, 1.15, 0.0).astype(np.float32) / 255
    assert np.abs(ours - ref.numpy().transpose(1, 2, 0)).max() <= 1 / 255 + 1e-6
    wheel = np.zeros((1, 6, 3), np.uint8)
    wheel[0] = [[200, 30, 30], [200, 200, 30], [30, 200, 30], [30, 200, 200], [30, 30, 200], [200, 30, 200]]
    hue = lambda x: cv2.cvtColor(x, cv2.COLOR_RGB2HSV_FULL)[0, :, 0].astype(int)  # noqa: E731
    turned = (hue(_twist(wheel, 1.0, 1.0, 1.0, 0.05)) - hue(wheel) + 128) % 256 - 128  # in 1/256 turns
    assert (turned > 0).all() and 4 < turned.mean() < 28, turned  # 0.05 turn is 12.8 of them
    grey = np.full((4, 4, 3), 117, np.uint8)
    assert (_twist(grey, 1.0, 1.0, 1.3, 0.08) == 117).all()


def test_depth_pooling_on_the_device_equals_pool_depth_for_any_box_and_flip():
    from dpr_data.loaders.device import pool_depth_boxes

    rng = np.random.default_rng(3)
    depth = rng.uniform(0.3, 4.0, (3, 40, 50)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.3] = 0
    depth[1, :20, :25] = 0  # whole invalid cells
    boxes = np.array([[0, 0, 50, 40], [3, 5, 29, 17], [10, 2, 7, 9]])
    flips = np.array([False, True, True])
    for r in (112, 128):
        pooled, ok = pool_depth_boxes(torch.from_numpy(depth), torch.from_numpy(boxes), torch.from_numpy(flips), r)
        for i, ((x0, y0, cw, ch), fl) in enumerate(zip(boxes, flips)):
            crop = depth[i, y0:y0 + ch, x0:x0 + cw]
            ref, ref_ok = pool_depth(np.ascontiguousarray(crop[:, ::-1] if fl else crop), r)
            np.testing.assert_allclose(pooled[i, 0].numpy(), ref, rtol=1e-6)
            assert (ok[i, 0].numpy() == ref_ok).all()
            # the CPU loader's path: one pooler over the whole frame, the box and the flip given to pool()
            cpu, cpu_ok = DepthPooler(depth[i]).pool(tuple(int(v) for v in (x0, y0, cw, ch)), bool(fl), r)
            np.testing.assert_allclose(cpu, pooled[i, 0].numpy(), rtol=1e-6)
            assert (cpu_ok == ok[i, 0].numpy()).all()
        assert not ok[1, 0].all()


def test_device_decode_gives_the_device_paths_views(shards, tmp_path):
    from dpr_data.loaders.augment import PhotometricAugment
    from dpr_data.loaders.device import DeviceViews, crop_views

    kw = dict(batch_size=6, resolution=64, seed=2, shuffle=False)
    a = next(iter(pretrain_loader(shards, "train", augment="device", **kw)))
    b = next(iter(pretrain_loader(shards, "train", augment="device-decode", **kw)))
    assert isinstance(b["jpeg"], list) and b["depth_raw"].dtype == torch.uint16 and b["box1"].shape == (6, 4)
    for k in ("coords1", "coords2", "aug1", "aug2"):
        torch.testing.assert_close(b[k], a[k])  # the same draws from the same seed
    from torchvision.io import decode_jpeg

    frames = torch.stack(decode_jpeg(list(b["jpeg"]), device="cpu"))
    crops = crop_views(frames, b["box1"], b["flip1"], 64)
    diff = (crops.float() - a["view1"].float()).abs()
    assert diff.mean() < 2.0 and diff.max() <= 64  # roi_align vs OpenCV's area/linear resize, on 0..255
    done = DeviceViews(64)(b, "cpu")
    ref = PhotometricAugment()(a)
    for k in ("depth1", "depth2", "depth_valid1", "depth_valid2"):
        torch.testing.assert_close(done[k], ref[k])
    for k in ("view1", "view2"):
        assert done[k].shape == (6, 3, 64, 64) and (done[k] - ref[k]).abs().mean() < 0.05
    assert not {"jpeg", "depth_raw", "box1", "aug2"} & set(done)
    # a truncated JPEG is caught by the loader (skipped and counted), never handed to the device
    out, bad = corrupt_copy(shards, tmp_path / "o", 1, lambda b: b[: len(b) // 2])
    got = keys(pretrain_loader(out, "train", augment="device-decode", batch_size=3, resolution=32, shuffle=False))
    assert bad not in got and len(got) == 21


def test_device_views_drop_a_frame_corrupt_inside_its_markers(shards):
    from dpr_data.loaders.device import DeviceViews

    b = next(iter(pretrain_loader(shards, "train", batch_size=4, resolution=32, seed=0, shuffle=False,
                                  augment="device-decode")))
    j = b["jpeg"][1].clone()
    j[len(j) // 3: len(j) // 3 + 400] = 0  # markers intact, entropy-coded data and tables wrecked
    b["jpeg"][1] = torch.cat([j[:200], j[len(j) // 2:]])
    keys_before = list(b["key"])
    views = DeviceViews(32)
    out = views(b, "cpu")
    assert views.errors == 1 and out["view1"].shape[0] == 3 and out["depth1"].shape[0] == 3
    assert out["key"] == [keys_before[0], *keys_before[2:]]


def test_finish_views_gives_one_batch_format_for_every_mode(shards):
    from dpr_data.loaders import FinishViews

    kw = dict(batch_size=5, resolution=64, seed=4, shuffle=False)
    ref = next(iter(pretrain_loader(shards, "train", **kw)))
    raw = next(iter(pretrain_loader(shards, "train", normalize=False, **kw)))
    assert raw["view1"].dtype == torch.uint8 and raw["view1"].shape == (5, 3, 64, 64)
    finish = FinishViews()
    exact = finish(raw, "cpu", 64)
    for k in ("view1", "view2", "coords1", "depth2", "depth_valid1"):
        torch.testing.assert_close(exact[k], ref[k], atol=1e-6, rtol=0)  # normalising later changes nothing
    for mode in ("device", "device-decode"):
        got = finish(next(iter(pretrain_loader(shards, "train", augment=mode, **kw))), "cpu", 64)
        assert set(got) == set(ref) and all(got[k].dtype == ref[k].dtype for k in ref if k != "key")
        assert (got["view1"] - ref["view1"]).abs().mean() < 0.05  # the float twin, and roi_align for device-decode
        torch.testing.assert_close(got["depth1"], ref["depth1"])


def test_a_truncated_shard_is_skipped_counted_or_raised(shards, tmp_path):
    import shutil

    out = tmp_path / "t"
    shutil.copytree(shards, out)
    shard = out / "train" / "scannet-train-000000.tar"  # 7 samples
    shard.write_bytes(shard.read_bytes()[: shard.stat().st_size // 2])
    lost = None
    for workers in (0, 1, 2, 3):  # the same policy and the same count for any worker count
        L = pretrain_loader(out, "train", batch_size=2, resolution=32, seed=0, shuffle=False, num_workers=workers)
        got = keys(L)
        assert len(got) == len(L) * 2, workers  # the other shards make up for the lost samples
        lost = L.errors if lost is None else lost
        assert L.errors == lost >= 3, workers  # each lost sample counted once
    with pytest.raises(Exception, match="scannet-train-000000.tar"):
        keys(pretrain_loader(out, "train", batch_size=2, resolution=32, seed=0, shuffle=False, on_error="raise"))


def test_a_worker_whose_whole_part_is_lost_makes_it_up_from_the_rest_of_the_share(shards, tmp_path):
    import shutil

    out = tmp_path / "t"
    shutil.copytree(shards, out)
    tars = sorted((out / "train").glob("*.tar"))
    for shard in tars[:-1]:  # all but the last shard: worker 0's whole part (in the unshuffled order) is lost
        shard.write_bytes(shard.read_bytes()[:700])
    counts = set()
    for workers in (0, 2):
        L = pretrain_loader(out, "train", batch_size=2, resolution=32, seed=0, shuffle=False, num_workers=workers)
        got = keys(L)
        assert len(got) == len(L) * 2 and all(k.startswith(_keys_of(tars[-1])) for k in got), workers
        counts.add(L.errors)
    assert len(counts) == 1


def _keys_of(tar) -> tuple[str, ...]:
    from dpr_data.shards.writer import iter_tar_samples

    return tuple(k for k, _ in iter_tar_samples(tar))


def test_a_split_with_nothing_decodable_fails_the_same_way_for_any_worker_count(shards, tmp_path):
    import shutil

    out = tmp_path / "t"
    shutil.copytree(shards, out)
    for shard in (out / "train").glob("*.tar"):
        shard.write_bytes(shard.read_bytes()[:700])  # a header and part of one member: nothing decodable
    keep_sizes_in_manifest(out)  # as if cut where the manifest says they end: only reading finds it
    for workers in (0, 2):
        with pytest.raises(Exception, match=r"no decodable sample in rank 0's share of the split"):
            keys(pretrain_loader(out, "train", batch_size=2, resolution=32, seed=0, num_workers=workers))


def test_fsspec_urls_read_like_local_folders(shards):
    import fsspec

    ref = keys(pretrain_loader(shards, "train", batch_size=3, resolution=32, seed=1))
    assert keys(pretrain_loader(f"file://{shards}", "train", batch_size=3, resolution=32, seed=1)) == ref
    assert keys(pretrain_loader(f"file://{shards}", "train", batch_size=3, resolution=32, seed=1,
                                num_workers=2)) == keys(pretrain_loader(shards, "train", batch_size=3, resolution=32,
                                                                        seed=1, num_workers=2))
    mem = fsspec.filesystem("memory")
    for f in shards.rglob("*"):
        if f.is_file():
            mem.pipe(f"/dpr-test/{f.relative_to(shards)}", f.read_bytes())
    assert keys(pretrain_loader("memory://dpr-test", "train", batch_size=3, resolution=32, seed=1)) == ref
    with pytest.raises(Exception, match="manifest.json: missing"):
        pretrain_loader("memory://nothing-here", "train", batch_size=3)


def test_worker_shares_smaller_than_a_batch_yield_nothing_instead_of_duplicates(shards):
    # 21 train samples over 2 ranks x 3 workers: shares of 4, 3, 3 samples; batch 3 -> 1 + 1 + 1 batches per rank
    seen = []
    for rank in (0, 1):
        L = pretrain_loader(shards, "train", batch_size=3, resolution=32, seed=0, num_workers=3, rank=rank,
                            world_size=2)
        got = keys(L)
        assert len(got) == len(L) * 3 == L.samples_per_epoch
        seen += got
    assert len(seen) == len(set(seen))  # disjoint, nothing repeated
    L = pretrain_loader(shards, "train", batch_size=4, resolution=32, seed=0, num_workers=3, rank=0, world_size=2)
    got = keys(L)  # shares 4, 3, 3 with batch 4: one worker has a batch, two have none (and must not hang or raise)
    assert len(L) == 1 and len(got) == 4 == len(set(got))
    with pytest.raises(ValueError, match="batch size must be >= 1"):
        pretrain_loader(shards, "train", batch_size=0)


def test_pad_mode_through_the_loader_gives_every_rank_the_same_batches(shards):
    # 21 samples over 4 ranks: drop gives 5 each (one sample unseen), pad 6 each (three seen twice)
    for mode, per_rank in (("drop", 5), ("pad", 6)):
        got = [keys(pretrain_loader(shards, "train", batch_size=1, resolution=32, seed=2, rank=r, world_size=4,
                                    mode=mode)) for r in range(4)]
        assert [len(g) for g in got] == [per_rank] * 4
        flat = [k for g in got for k in g]
        assert len(set(flat)) == (20 if mode == "drop" else 21)
    with pytest.raises(ValueError, match="mode must be"):
        pretrain_loader(shards, "train", batch_size=1, mode="bogus")


def test_only_this_projects_member_types_decode(tmp_path):
    import io
    import pickle

    from dpr_data.shards.decode import DecodeError, decode_member

    buf = io.BytesIO()
    np.save(buf, np.array([{"a": 1}], dtype=object), allow_pickle=True)  # an object array: needs unpickling
    with pytest.raises(DecodeError, match="invalid npy"):
        decode_member("npy", buf.getvalue())
    for ext in ("pyd", "pickle", "pth", "pt"):
        with pytest.raises(DecodeError, match="unknown member type"):
            decode_member(ext, pickle.dumps({"a": 1}))
    import cv2

    deep = np.array([[0, 300, 65535]], np.uint16)  # values a uint8 decoder would clip or rescale
    ok, png = cv2.imencode(".png", deep)
    got = decode_member("depth.png", png.tobytes())
    assert got.dtype == np.uint16 and (got == deep).all()


def _frame(h=240, w=320, seed=0) -> np.ndarray:
    """A photo-like frame: smooth shading, edges and fine texture (what area averaging and DCT scaling differ on)."""
    yy, xx = np.mgrid[:h, :w].astype(np.float32)
    rng = np.random.default_rng(seed)
    img = np.stack([120 + 80 * np.sin(xx / 23) * np.cos(yy / 31), 110 + 90 * ((xx // 40 + yy // 30) % 2),
                    128 + 60 * np.sin((xx + yy) / 11)], -1) + rng.normal(0, 6, (h, w, 3))
    return np.clip(img, 0, 255).astype(np.uint8)


def test_a_jpeg_decoded_at_a_fraction_of_its_size_is_the_area_average_of_the_full_decode():
    """libjpeg-turbo's scaled IDCT (JPEG_REDUCTIONS) against a full decode then INTER_AREA: within 2 grey levels on
    average on a textured, grainy frame (1.7 at 1/2, 1.2 at 1/4, 0.8 at 1/8), 99% of values within 10; bad input is a DecodeError either way (truncated, corrupt, another size than the depth)."""
    from dpr_data.shards.decode import DecodeError, decode_jpeg

    data = cv2.imencode(".jpg", _frame()[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 92])[1].tobytes()
    full = decode_jpeg(data)
    assert full.shape == (240, 320, 3)
    for k in (2, 4, 8):
        small = decode_jpeg(data, k, size=(240, 320))
        assert small.shape == (240 // k, 320 // k, 3)
        ref = cv2.resize(full, (320 // k, 240 // k), interpolation=cv2.INTER_AREA)
        err = np.abs(small.astype(int) - ref)
        assert err.mean() < 2.0 and np.percentile(err, 99) <= 10, (k, err.mean(), np.percentile(err, 99))
    for bad in (data[: len(data) // 2], data[:600] + bytes(400) + data[1000:], b"not a jpeg"):
        for k in (1, 2):
            with pytest.raises(DecodeError, match="undecodable jpg"):
                decode_jpeg(bad, k)
    with pytest.raises(DecodeError, match=r"depth \(240, 321\) and rgb \(240, 320\) differ in size"):
        decode_jpeg(data, 2, size=(240, 321))
    with pytest.raises(RuntimeError, match="reduce must be one of"):
        decode_jpeg(data, 3)


def test_crops_that_shrink_2x_or_more_come_from_a_smaller_level_close_to_inter_area():
    """The loader's Pyramid (area halvings, or a JPEG's scaled decode, then bilinear under 2x) against INTER_AREA
    from the full-size crop, for boxes on the level's grid (on_level) shrinking 2x to 7.8x to 56 px views: within
    2 grey levels on average on a textured frame, where plain bilinear from full size is 3-4x further off."""
    from dpr_data.loaders.pretrain import Pyramid, on_level, reduction

    img = _frame(480, 640, 1)
    rng = np.random.default_rng(0)
    errs, plain = [], []
    for _ in range(40):
        cw = int(rng.integers(112, 440))
        ch = min(480, int(cw * rng.uniform(0.75, 1.33)))
        x0, y0 = int(rng.integers(0, 640 - cw + 1)), int(rng.integers(0, 480 - ch + 1))
        k = reduction((x0, y0, cw, ch), 56)
        x0, y0, cw, ch = box = on_level((x0, y0, cw, ch), k, 480, 640)
        assert k >= 2 and all(v % k == 0 for v in box) and x0 + cw <= 640 and y0 + ch <= 480
        flip = bool(rng.random() < 0.5)
        crop = img[y0:y0 + ch, x0:x0 + cw]
        ref = cv2.resize(crop, (56, 56), interpolation=cv2.INTER_AREA)
        ref = ref[:, ::-1] if flip else ref
        got = Pyramid(img).view(box, flip, 56, k)
        assert got.shape == (56, 56, 3)
        errs.append(np.abs(got.astype(int) - ref).mean())
        lin = cv2.resize(crop, (56, 56), interpolation=cv2.INTER_LINEAR)
        plain.append(np.abs((lin[:, ::-1] if flip else lin).astype(int) - ref).mean())
    assert np.mean(errs) < 2.0 and max(errs) < 3.5 and np.mean(plain) > 2 * np.mean(errs), \
        (np.mean(errs), max(errs), np.mean(plain))
    assert reduction((0, 0, 111, 100), 56) == 1 and reduction((0, 0, 450, 300), 56) == 8
    box = (5, 9, 100, 90)  # shrinks under 2x: straight from the full-size image, bilinear
    ref = cv2.resize(img[9:99, 5:105], (56, 56), interpolation=cv2.INTER_LINEAR)
    assert np.array_equal(Pyramid(img).view(box, False, 56), ref)
    half = Pyramid(cv2.resize(img, (320, 240), interpolation=cv2.INTER_AREA), 2, (480, 640))  # decoded at 1/2
    assert np.array_equal(half.view((200, 100, 240, 200), True, 56, 4),
                          Pyramid(img).view((200, 100, 240, 200), True, 56, 4))


def test_a_crop_smaller_than_its_view_is_jittered_and_blurred_at_its_own_size_within_half_a_grey_level():
    """render_view jitters, greys and blurs a crop of fewer pixels than its view before resizing it up (the blur's
    sigma and size scaled to the crop, per axis): against the same view made the other way round (resize, then
    photometric_u8) within 0.5 grey levels on average and 1.5 in any view, on a grainy textured frame, every step on;
    a crop at least as large as its view is made as before, bit for bit."""
    from dpr_data.loaders.pretrain import VIEW1, Pyramid, draw_view, photometric_u8, render_view, resize_view

    img = _frame()
    rng = np.random.default_rng(3)
    always = ViewAugment(blur_p=1.0, solarize_p=0.5, jitter_p=1.0, gray_p=0.3)
    errs, same = [], 0
    for i in range(120):
        d = draw_view(240, 320, always if i % 2 else VIEW1, 224, rng)
        pyramid = Pyramid(img)
        crop = pyramid.crop(d.box, d.reduce)
        old = photometric_u8(resize_view(crop, d.flip, 224), d.params, normalize=False)
        new = render_view(pyramid, None, d, 224, normalize=False)["view"]
        assert new.shape == old.shape == (3, 224, 224) and new.dtype == np.uint8
        if crop.shape[0] * crop.shape[1] < 224 * 224:
            errs.append(np.abs(new.astype(int) - old).mean())
        else:
            assert np.array_equal(new, old)
            same += 1
    assert len(errs) > 60 and same > 5, (len(errs), same)
    assert np.mean(errs) < 0.5 and max(errs) < 1.5, (np.mean(errs), max(errs))


def _freshly_mapped_pages(size: int = 80 << 20) -> int:
    """Minor page faults of allocating and filling `size` bytes again after freeing them (0: the memory was reused)."""
    import resource

    a = np.ones(size, np.uint8)
    del a
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    a = np.ones(size, np.uint8)
    del a
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before


def _report_worker(path, worker_id):
    import json

    from dpr_data.loaders.stream import reuse_freed_memory

    taken = reuse_freed_memory()  # as the loader's own set-up did just before: whether this allocator takes it
    path.write_text(json.dumps({"cv2_threads": cv2.getNumThreads(), "faults": _freshly_mapped_pages(), "taken": taken}))


def test_loader_workers_run_opencv_on_one_thread_and_reuse_a_batchs_memory(shards, tmp_path):
    """Each worker: OpenCV on one thread, and a batch-sized allocation after a free served from the memory freed
    (glibc 2.35 or later; the stream made 18-26% more float32 batches at 224 px with 2 workers so), before the caller's own
    worker_init_fn, which still runs; this process's allocator is left as it was."""
    import functools
    import json
    import platform

    report = tmp_path / "worker.json"
    loader = pretrain_loader(shards, "train", batch_size=2, resolution=32, num_workers=1,
                             worker_init_fn=functools.partial(_report_worker, report))
    next(iter(loader))
    seen = json.loads(report.read_text())
    assert seen["cv2_threads"] == 1
    if not seen["taken"]:
        pytest.skip(f"this allocator ({' '.join(platform.libc_ver())}) keeps its own thresholds: left as it is")
    assert seen["faults"] <= 10, seen  # 80 MB is 20480 pages (40 huge pages) faulted in when mapped anew
    assert _freshly_mapped_pages() > 10  # the test process (no worker_init_fn): fresh pages, as before


def test_the_loaders_normalised_batch_is_each_views_own_normalisation(shards):
    """normalize=True writes float32 in collate: the same values, bit for bit, as normalising each uint8 view."""
    from dpr_data.loaders.pretrain import MEAN, STD

    kw = dict(batch_size=5, resolution=48, seed=4, shuffle=False)
    a = next(iter(pretrain_loader(shards, "train", **kw)))
    b = next(iter(pretrain_loader(shards, "train", normalize=False, **kw)))
    for k in ("view1", "view2"):
        assert a[k].dtype == torch.float32 and b[k].dtype == torch.uint8
        levels = np.arange(256, dtype=np.float32)
        lut = ((levels[:, None] / 255.0 - MEAN) / STD).astype(np.float32)  # (256, 3)
        want = np.stack([lut[b[k].numpy()[:, c], c] for c in range(3)], 1)
        assert np.array_equal(a[k].numpy(), want)
    for k in ("coords1", "depth2", "depth_range"):
        assert torch.equal(a[k], b[k])


def test_a_batch_array_is_handed_out_again_only_once_nothing_refers_to_it():
    import pickle
    import threading
    import weakref

    from dpr_data.loaders.stream import BatchBuffers

    pool = BatchBuffers(keep=2, shapes=3)  # two kept of each shape and dtype, for the last three shapes
    key = ((4, 3), np.dtype(np.float32).str)
    a = pool.empty((4, 3), np.float32)
    t = torch.from_numpy(a)
    row = t[1]  # a view of the tensor
    del a, t
    b = pool.empty((4, 3), np.float32)
    assert not np.shares_memory(b, row.numpy())  # held through a view of a tensor on it: not handed out
    assert [x is b for x in pool._arrays[key]] == [False, True]
    wb = weakref.ref(b)  # (a weak reference leaves it free)
    del b
    again = pool.empty((4, 3), np.float32)  # dropped: the same array again, not a new one
    assert again is wb() and len(pool._arrays[key]) == 2
    del again
    # all of a shape's held: the newest takes the oldest's place, which stays its holder's (unchanged)
    row[:] = 7
    c, d = pool.empty((4, 3), np.float32), pool.empty((4, 3), np.float32)
    assert c is wb() and not np.shares_memory(d, row.numpy()) and not np.shares_memory(c, row.numpy())
    assert [x is y for x, y in zip(pool._arrays[key], (c, d))] == [True, True] and (row.numpy() == 7).all()
    del row, c, d
    assert BatchBuffers(keep=0).empty((2,), np.uint8).shape == (2,)  # keep=0: every array new, none kept
    for shape in ((1,), (2,), (3,)):  # three newer shapes: the oldest (4, 3) is let go
        pool.empty(shape, np.uint8)
    assert key not in pool._arrays and len(pool._arrays) == 3
    copy = pickle.loads(pickle.dumps(pool))  # a worker's copy: the same limits, none of this process's arrays
    assert (copy.keep, copy.shapes) == (2, 3) and not copy._arrays
    # threads that each hold what they took never share an array: each keeps the value it wrote
    got, lock = [], threading.Lock()

    def take(n):
        for _ in range(200):
            x = pool.empty((16,), np.float32)
            x[:] = n
            with lock:
                got.append((n, x))

    threads = [threading.Thread(target=take, args=(n,)) for n in range(4)]
    [th.start() for th in threads]
    [th.join() for th in threads]
    assert len({x.__array_interface__["data"][0] for _, x in got}) == len(got) == 800
    assert all((x == n).all() for n, x in got)


@pytest.mark.parametrize("workers", [0, 1])
def test_batches_kept_by_the_caller_keep_their_values_while_the_loader_goes_on(shards, workers):
    """The loader reuses a batch's arrays only once the caller lets go: batches kept in a list are each their own,
    as a loader that allocates every batch anew makes them (in this process, or sent from a worker process)."""
    from dpr_data.loaders import pretrain as P

    kw = dict(batch_size=3, resolution=40, seed=1, shuffle=False)
    for normalize in (True, False):
        kept = list(pretrain_loader(shards, "train", normalize=normalize, num_workers=workers, **kw))
        fresh = P.PretrainTransform(40, normalize=normalize)
        plain = list(P.ShardLoader(shards, "train", fresh, lambda s: P.collate(s, normalize, None),
                                   batch_size=3, seed=1, shuffle=False, kind="scannet"))
        assert len(kept) == len(plain) >= 3
        for a, b in zip(kept, plain):
            assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a if k != "key")
        for a, b in zip(kept, kept[1:]):  # no two kept batches on the same memory
            assert not np.shares_memory(a["view1"].numpy(), b["view1"].numpy())
        if workers:
            continue
        # a loop that drops each batch gets the pool's arrays back: four (view1 and view2 of the batch the loop
        # variable holds, and of the next) serve every batch
        import weakref

        loader = pretrain_loader(shards, "train", normalize=normalize, **kw)
        pool = loader.transform.batches
        n, first = 0, None
        for b in loader:
            views = pool._arrays[(tuple(b["view1"].shape), np.dtype(b["view1"].numpy().dtype).str)]
            for k in ("view1", "view2"):
                assert any(np.shares_memory(b[k].numpy(), v) for v in views), (n, k)
            if n == 1:  # batches 0 and 1 made the four (weak references: they leave the arrays free)
                first = [weakref.ref(v) for v in views]
            n += 1
        assert n >= 5 and len(first) == 4  # more batches than arrays, all of them served by the same four
        assert len(views) == 4 and all(w() is v for w, v in zip(first, views))


def test_color_hsv_draws_the_same_views_and_says_so_in_its_parameters(shards):
    from dpr_data.loaders.augment import PhotometricAugment

    kw = dict(batch_size=6, resolution=64, seed=2, shuffle=False)
    twist = next(iter(pretrain_loader(shards, "train", augment="device", **kw)))
    hsv = next(iter(pretrain_loader(shards, "train", augment="device", color="hsv", **kw)))
    assert torch.equal(twist["view1"], hsv["view1"]) and torch.equal(twist["coords2"], hsv["coords2"])
    assert (twist["aug1"][:, 9] == 0).all() and (hsv["aug1"][:, 9] == 1).all()
    assert torch.equal(twist["aug2"][:, :9], hsv["aug2"][:, :9])
    loader_hsv = next(iter(pretrain_loader(shards, "train", color="hsv", **kw)))
    done = PhotometricAugment()(hsv)
    for k in ("view1", "view2"):  # the device twin follows the flag: it matches the loader's HSV steps
        levels = (done[k] - loader_hsv[k]).abs() * 0.229 * 255
        assert levels.mean() < 1.0 and levels.max() < 8
    with pytest.raises(ValueError, match="color must be one of twist, hsv"):
        pretrain_loader(shards, "train", color="rgb", **kw)

"""The cells the losses pair and pool are where a real torchvision ResNet18's feature cells look."""

import pytest
import torch
import torchvision

from dpr_data.loaders.cells import cell_centres, feature_cells

PAD = 256  # a multiple of the stride, wider than ResNet18's half receptive field (217 px)


def receptive_field_centres(resolution: int) -> list[float]:
    """Centres (continuous view x, pixel k spanning [k, k + 1)) of the receptive fields of a row of a real ResNet18's
    cells for an R px wide view: the view sits at x = PAD in a wider canvas, so no field is clipped in x (the
    canvas is one cell high: clipping in y leaves a field's x extent alone), every weight is positive and BN the
    identity, so the gradient of a cell is non-zero on exactly its field, whose midpoint is the centre. The max
    pool's gradient reaches one element of its window, not the window (its field): it is measured as an average
    pool of the same window, stride and padding."""
    net = torchvision.models.resnet18(weights=None)
    mp = net.maxpool
    net.maxpool = torch.nn.AvgPool2d(mp.kernel_size, mp.stride, mp.padding)
    with torch.no_grad():
        for m in net.modules():
            if isinstance(m, torch.nn.Conv2d):
                m.weight.copy_(torch.full_like(m.weight, 0.01))
    net.eval()
    body = torch.nn.Sequential(*list(net.children())[:-2])
    assert body(torch.zeros(1, 3, resolution, resolution)).shape[-1] == feature_cells(resolution)
    x = torch.ones(1, 3, 32, resolution + 2 * PAD, requires_grad=True)
    fmap = body(x)
    centres = []
    for i in range(feature_cells(resolution)):
        (g,) = torch.autograd.grad(fmap[0, :, 0, PAD // 32 + i].sum(), x, retain_graph=True)
        cols = torch.nonzero(g[0].abs().sum((0, 1)) > 0)[:, 0]
        centres.append((float(cols.min()) + float(cols.max()) + 1) / 2 - PAD)
    return centres


@pytest.mark.parametrize("resolution", [112, 224])
def test_cell_centres_are_a_real_resnet18s_receptive_field_centres(resolution):
    want = receptive_field_centres(resolution)
    got = (cell_centres(resolution) * resolution).tolist()
    assert got == pytest.approx(want, abs=0.5), (got, want)
    naive = [(i + 0.5) * resolution / feature_cells(resolution) for i in range(feature_cells(resolution))]
    assert max(abs(a - b) for a, b in zip(naive, want)) > 10  # what (i + 0.5) / F would have placed

"""TensorBoard panels: the palette, the label colouring with its grey for ignored labels, the heat map's ramp, and
the panel set of a training-path output."""

import math

import torch

from epos_lightning.lit.panels import colorize_labels, epos_panels, heat_map, label_palette
from epos_lightning.model import pixel_metrics
from epos_lightning.model.loss import IGNORE_LABEL
from epos_lightning.model.outputs import EposSparseOutput


def test_palette_black_background_and_distinct_colours():
    pal = label_palette(40)
    assert pal.shape == (40, 3) and torch.equal(pal[0], torch.zeros(3))
    assert ((pal >= 0) & (pal <= 1)).all()
    d = torch.cdist(pal, pal) + torch.eye(40) * 10
    assert float(d.min()) > 0.02


def test_labels_coloured_by_the_palette_and_ignored_ones_grey():
    label = torch.tensor([[0, 3], [IGNORE_LABEL, 99]])
    rgb = colorize_labels(label, 5)
    pal = label_palette(5)
    assert torch.equal(rgb[:, 0, 0], pal[0]) and torch.equal(rgb[:, 0, 1], pal[3])
    assert torch.equal(rgb[:, 1, 0], torch.full((3,), 0.5)) and torch.equal(rgb[:, 1, 1], torch.full((3,), 0.5))


def test_heat_map_runs_from_blue_to_red_and_is_black_outside_the_mask():
    values = torch.tensor([[0.0, 2.0, 1.0, 5.0]])
    mask = torch.tensor([[True, True, True, False]])
    rgb = heat_map(values, mask)
    assert torch.allclose(rgb[:, 0, 0], torch.tensor([0.0, 0.0, 1.0]), atol=1e-6)  # 0: blue
    assert torch.allclose(rgb[:, 0, 1], torch.tensor([1.0, 0.0, 0.0]), atol=1e-6)  # the maximum: red
    # Half way: hue 2 pi / 3 (green), the ramp being linear in hue.
    assert torch.allclose(rgb[:, 0, 2], torch.tensor([0.0, 1.0, 0.0]), atol=1e-5)
    assert torch.equal(rgb[:, 0, 3], torch.zeros(3))
    assert math.isclose(float(heat_map(values, mask, vmax=4.0)[0, 0, 2]), 0.0, abs_tol=1e-6)  # 1/4 of the way


def test_panels_of_a_training_output():
    m, n, h, w = 2, 4, 6, 8
    obj_label = torch.zeros(1, h, w, dtype=torch.long)
    obj_label[0, 1:4, 2:5] = 2
    idx = (obj_label[0] > 0).nonzero()
    P = len(idx)
    index = torch.cat([torch.zeros(P, 1, dtype=torch.long), torch.full((P, 1), 1), idx], 1)  # (b, k, i, j)
    out = EposSparseOutput(obj_logits=torch.randn(1, m + 1, h, w), frag_logits=torch.randn(P, n),
                           frag_coords=torch.randn(P, n, 3), index=index)
    batch = {"image": torch.rand(1, 3, 4 * h, 4 * w), "obj_label": obj_label,
             "frag_label": torch.randint(0, n, (1, h, w)), "frag_coords": torch.rand(1, h, w, 3)}
    metrics = pixel_metrics(out, obj_label, batch["frag_label"], batch["frag_coords"])
    panels = epos_panels(batch, out, metrics, n)
    assert set(panels) == {"input", "obj_labels", "frag_labels", "coord_err"}
    assert panels["input"].shape == (3, 4 * h, 4 * w)
    assert panels["obj_labels"].shape == panels["frag_labels"].shape == (3, 4 * h, 8 * w)  # GT | prediction
    assert panels["coord_err"].shape == (3, 4 * h, 4 * w)
    # The GT object map's left half: object 2's colour on its (upsampled) pixels, black elsewhere.
    left = panels["obj_labels"][:, :, :4 * w]
    assert torch.equal(left[:, 4 * 2, 4 * 3], label_palette(m + 1)[2]) and torch.equal(left[:, 0, 0], torch.zeros(3))
    # No error outside the foreground.
    assert torch.equal(panels["coord_err"][:, 0, 0], torch.zeros(3))

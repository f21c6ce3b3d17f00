"""Correspondences on constructed network outputs whose answer is known by hand."""

import math

import torch

from epos_lightning.inference import establish_correspondences, group_problems
from epos_lightning.model.outputs import EposSparseOutput


def _output():
    m, n, h, w = 2, 3, 2, 3
    obj_logits = torch.zeros(1, m + 1, h, w)
    obj_logits[0, 1, 0, 1] = 5.0  # object 0 at pixel (0, 1): a = e^5 / (e^5 + 2)
    obj_logits[0, 2, 1, 2] = 5.0  # object 1 at pixel (1, 2)
    index = torch.tensor([[0, 0, 0, 1], [0, 1, 1, 2], [0, 1, 0, 0]])  # the last one has a = 1/3 ... kept (> 0.1)
    frag_logits = torch.tensor([[0.0, 0.0, -10.0],     # two equally likely fragments -> two correspondences
                                [3.0, 0.0, 0.0],       # one dominant fragment
                                [math.log(2.0), 0.0, -20.0]])  # ratio exactly 0.5: strict > drops fragment 1
    frag_coords = torch.zeros(3, n, 3)
    frag_coords[0, 0] = torch.tensor([0.5, 0.0, 0.0])
    frag_coords[0, 1] = torch.tensor([0.0, -1.0, 0.0])
    frag_coords[1, 0] = torch.tensor([0.0, 0.0, 0.25])
    centers = torch.arange(m * n * 3, dtype=torch.float32).view(m, n, 3)
    sizes = torch.tensor([[10.0, 20.0, 30.0], [40.0, 50.0, 60.0]])
    return EposSparseOutput(obj_logits, index, frag_logits, frag_coords), centers, sizes


def test_known_answer():
    out, centers, sizes = _output()
    c = establish_correspondences(out, centers, sizes, stride=4, tau_a=0.1, tau_b=0.5)
    assert len(c) == 4
    a0 = math.exp(5) / (math.exp(5) + 2)
    # Pixel (0, 1) of object 0: fragments 0 and 1, each b = 1/2 (up to e^-10).
    first = (c.batch == 0) & (c.obj == 0)
    assert c.frag[first].tolist() == [0, 1]
    torch.testing.assert_close(c.points_3d[first], torch.stack([centers[0, 0] + 10 * torch.tensor([0.5, 0, 0]),
                                                                 centers[0, 1] + 20 * torch.tensor([0, -1.0, 0])]))
    torch.testing.assert_close(c.points_2d[first], torch.tensor([[5.5, 1.5], [5.5, 1.5]]))  # 4 * 1 + 1.5, 4 * 0 + 1.5
    torch.testing.assert_close(c.confidence[first], torch.full((2,), a0 / 2), atol=1e-4, rtol=0)
    assert c.pixel_id[first].tolist() == [1, 1]
    # Pixel (1, 2) of object 1: one fragment; pixel (0, 0) of object 1: ratio 0.5 exactly is not > 0.5.
    second = c.obj == 1
    assert sorted(c.pixel_id[second].tolist()) == [0, 5]
    assert c.frag[second].tolist().count(0) == 2
    torch.testing.assert_close(c.points_3d[(c.obj == 1) & (c.pixel_id == 5)],
                               (centers[1, 0] + 40 * torch.tensor([0, 0, 0.25]))[None])


def test_tau_a_and_centres_only():
    out, centers, sizes = _output()
    c = establish_correspondences(out, centers, sizes, tau_a=0.5)
    assert set(c.pixel_id.tolist()) == {1, 5}  # a = 1/3 at pixel 0 is below 0.5
    c = establish_correspondences(out, centers, sizes, use_regression=False)
    torch.testing.assert_close(c.points_3d, centers[c.obj, c.frag])


def test_grouping_pads_orders_and_caps():
    out, centers, sizes = _output()
    c = establish_correspondences(out, centers, sizes)
    p = group_problems(c, [(0, 1), (0, 0), (0, 1)])
    assert p.points_2d.shape == (3, 2, 2) and p.valid.sum(1).tolist() == [2, 2, 2]
    assert (p.confidences[0, :-1] >= p.confidences[0, 1:]).all()  # descending s
    capped = group_problems(c, [(0, 0)], max_correspondences=1)
    assert capped.valid.tolist() == [[True]]
    empty = group_problems(c, [(0, 5)])
    assert empty.valid.shape == (1, 0)

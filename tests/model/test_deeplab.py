"""EposNet: shapes per backbone, no downloads, weights from a local file, frozen batch norm and stages, and the
sparse (gathered) heads against the full dense heads on the training and the inference paths."""

from __future__ import annotations

import pytest
import torch
from torchvision.models import mobilenet_v3_large

from epos_lightning.model import (
    EposNet,
    confident_index,
    epos_loss,
    foreground_index,
    gather_dense,
)

MOBILE = "mobilenet_v3_large"


@pytest.mark.parametrize("backbone, rates", [("resnet50", (12, 24, 36)), ("resnet101", (12, 24, 36)),
                                             (MOBILE, (6, 12, 18))])
def test_shapes_per_backbone(backbone, rates):
    m, n = 3, 5
    net = EposNet(m, n, backbone=backbone).eval()
    assert net.aspp_rates == rates
    with torch.no_grad():
        out = net(torch.rand(1, 3, 64, 96))
    assert out.obj_logits.shape == (1, m + 1, 16, 24)
    assert out.frag_logits.shape == (1, m, n, 16, 24)
    assert out.frag_coords.shape == (1, m, n, 3, 16, 24)
    assert net.obj_head.out_channels + net.frag_head.out_channels + net.coord_head.out_channels == 4 * m * n + m + 1


def test_bad_arguments():
    with pytest.raises(ValueError, match="backbone"):
        EposNet(2, 4, backbone="xception_65")
    with pytest.raises(ValueError, match="num_objects"):
        EposNet(0, 4, backbone=MOBILE)
    with pytest.raises(ValueError, match="frozen_stages"):
        EposNet(2, 4, backbone=MOBILE, frozen_stages=7)
    for bad in (0, 128.0, True):
        with pytest.raises(ValueError, match="decoder_channels"):
            EposNet(2, 4, backbone=MOBILE, decoder_channels=bad)
    net = EposNet(2, 4, backbone=MOBILE)
    with pytest.raises(ValueError, match="divisible by 4"):
        net(torch.rand(1, 3, 62, 96))
    with pytest.raises(ValueError, match="image"):
        net(torch.rand(3, 64, 96))
    with pytest.raises(ValueError, match="weights"):
        EposNet(2, 4, backbone=MOBILE, weights="/nonexistent/weights.pth")


def test_local_weights_file(tmp_path):
    torch.manual_seed(0)
    ref = mobilenet_v3_large(weights=None, dilated=True)
    path = tmp_path / "mbv3.pth"
    torch.save(ref.state_dict(), path)
    net = EposNet(2, 4, backbone=MOBILE, weights=path)
    assert torch.equal(net.backbone.stages[0][0][0].weight, ref.features[0][0].weight)
    assert torch.equal(net.backbone.stages[4][-1][1].running_var, ref.features[16][1].running_var)
    # a segmentation-style checkpoint (keys under "backbone.")
    seg = tmp_path / "seg.pth"
    torch.save({"backbone." + k: v for k, v in ref.state_dict().items()}, seg)
    net2 = EposNet(2, 4, backbone=MOBILE, weights=seg)
    assert torch.equal(net2.backbone.stages[2][0].block[0][0].weight, ref.features[4].block[0][0].weight)
    # a torchvision DeepLabv3 checkpoint: backbone (keys without "features.") and ASPP
    from torchvision.models.segmentation import deeplabv3_mobilenet_v3_large

    dl = deeplabv3_mobilenet_v3_large(weights=None, weights_backbone=None, num_classes=3, aux_loss=False)
    dl_path = tmp_path / "deeplab.pth"
    torch.save(dl.state_dict(), dl_path)
    net3 = EposNet(2, 4, backbone=MOBILE, weights=dl_path, separable=False)
    assert torch.equal(net3.backbone.stages[0][0][0].weight, dl.backbone["0"][0].weight)
    assert torch.equal(net3.aspp.project[0].weight, dl.classifier[0].project[0].weight)
    assert torch.equal(net3.aspp.convs[1][0].weight, dl.classifier[0].convs[1][0].weight)
    with pytest.raises(ValueError, match="separable=False"):  # its dense ASPP does not fit the separable one
        EposNet(2, 4, backbone=MOBILE, weights=dl_path)
    bad = tmp_path / "bad.pth"
    torch.save({"features.0.0.weight": ref.features[0][0].weight}, bad)
    with pytest.raises(ValueError, match="lacks"):
        EposNet(2, 4, backbone=MOBILE, weights=bad)


def test_frozen_batch_norm_keeps_statistics_and_trains_affine():
    net = EposNet(2, 4, backbone=MOBILE, freeze_bn=True).train()
    bns = [mod for mod in net.modules() if isinstance(mod, torch.nn.BatchNorm2d)]
    assert bns and all(not bn.training for bn in bns)
    assert all(bn.weight.requires_grad for bn in bns)
    assert net.aspp.project[3].training  # dropout still in training mode
    before = [bn.running_mean.clone() for bn in bns]
    net(torch.rand(2, 3, 32, 32)).obj_logits.sum().backward()
    assert all(torch.equal(a, bn.running_mean) for a, bn in zip(before, bns))
    assert bns[0].weight.grad is not None
    # without freezing, training mode updates the statistics
    net2 = EposNet(2, 4, backbone=MOBILE, freeze_bn=False).train()
    bn2 = next(mod for mod in net2.modules() if isinstance(mod, torch.nn.BatchNorm2d))
    mean = bn2.running_mean.clone()
    net2(torch.rand(2, 3, 32, 32))
    assert not torch.equal(mean, bn2.running_mean)


def test_trainable_statistics_refuse_a_batch_of_one():
    assert EposNet(2, 4, backbone=MOBILE).freeze_bn  # the paper's setting is the default
    with pytest.raises(ValueError, match="batch of 1"):
        EposNet(2, 4, backbone=MOBILE, freeze_bn=False).train()(torch.rand(1, 3, 32, 32))


def test_frozen_stages():
    net = EposNet(2, 4, backbone=MOBILE, freeze_bn=False, frozen_stages=2).train()
    stages = net.backbone.stages
    assert all(not p.requires_grad for s in stages[:2] for p in s.parameters())
    assert all(p.requires_grad for s in stages[2:] for p in s.parameters())
    assert all(not mod.training for mod in stages[:2].modules() if isinstance(mod, torch.nn.BatchNorm2d))
    assert all(mod.training for mod in stages[2:].modules() if isinstance(mod, torch.nn.BatchNorm2d))


def _random_net(m, n, **kwargs):
    torch.manual_seed(0)
    # larger head weights than the 0.01 default, so that the comparison is not trivially small numbers
    net = EposNet(m, n, backbone=MOBILE, head_init_std=0.5, aspp_dropout=0.0, **kwargs).double().eval()
    with torch.no_grad():
        for head in (net.obj_head, net.frag_head, net.coord_head):
            head.bias.normal_()
    return net


def test_gathered_training_path_equals_full_heads():
    m, n = 4, 6
    net = _random_net(m, n)
    image = torch.rand(2, 3, 32, 48, dtype=torch.float64)
    label = torch.randint(0, m + 1, (2, 8, 12))
    label[0, :2] = 255
    frag_label = torch.randint(0, n, (2, 8, 12))
    coords = torch.randn(2, 8, 12, 3, dtype=torch.float64)

    sparse = net.forward_train(image, label)
    full = gather_dense(net(image), foreground_index(label, m))
    assert sparse.index.shape[0] == int(((label >= 1) & (label <= m)).sum())
    assert len(set(sparse.index[:, 1].tolist())) == m  # every object present: several groups
    torch.testing.assert_close(sparse.index, full.index)
    torch.testing.assert_close(sparse.obj_logits, full.obj_logits)
    torch.testing.assert_close(sparse.frag_logits, full.frag_logits)
    torch.testing.assert_close(sparse.frag_coords, full.frag_coords)

    # the same loss and the same gradients through both paths
    grads = []
    for out in (sparse, full):
        net.zero_grad()
        epos_loss(out, label, frag_label, coords).total.backward()
        grads.append([p.grad.clone() for p in (net.frag_head.weight, net.coord_head.bias, net.decoder[0][0].weight)])
    for a, b in zip(*grads):
        torch.testing.assert_close(a, b)


def test_decoder_channels():
    """A narrower decoder: the features and the heads' inputs have its width, and the gathered training path still
    equals the full heads."""
    m, n, c = 3, 4, 32
    net = _random_net(m, n, decoder_channels=c)
    image = torch.rand(2, 3, 32, 48, dtype=torch.float64)
    with torch.no_grad():
        assert net.features(image).shape == (2, c, 8, 12)
        assert {h.in_channels for h in (net.obj_head, net.frag_head, net.coord_head)} == {c}
        label = torch.randint(0, m + 1, (2, 8, 12))
        sparse = net.forward_train(image, label)
        full = gather_dense(net(image), foreground_index(label, m))
    torch.testing.assert_close(sparse.frag_logits, full.frag_logits)
    torch.testing.assert_close(sparse.frag_coords, full.frag_coords)


def test_gathered_inference_path_equals_full_heads():
    m, n = 3, 4
    net = _random_net(m, n)
    image = torch.rand(1, 3, 32, 48, dtype=torch.float64)
    with torch.no_grad():
        net.obj_head.weight.mul_(0.02)  # spread-out object probabilities, so pixels pass for several objects
        dense = net(image)
        tau = float(torch.softmax(dense.obj_logits, 1)[:, 1:].median())
        sparse = net.forward_infer(image, tau_a=tau)
    prob = torch.softmax(dense.obj_logits, 1)[:, 1:]
    assert sparse.index.shape[0] == int((prob > tau).sum()) > 0
    pixels = sparse.index[:, [0, 2, 3]]
    assert torch.unique(pixels, dim=0).shape[0] < pixels.shape[0]  # some pixel kept for several objects
    full = gather_dense(dense, confident_index(dense.obj_logits, tau))
    torch.testing.assert_close(sparse.index, full.index)
    torch.testing.assert_close(sparse.frag_logits, full.frag_logits)
    torch.testing.assert_close(sparse.frag_coords, full.frag_coords)


def test_foreground_index_and_empty_sparse_heads():
    label = torch.tensor([[[0, 1, 255], [2, 0, 3]]])
    idx = foreground_index(label, num_objects=2)  # 3 > m counts as not foreground
    assert idx.tolist() == [[0, 0, 0, 1], [0, 1, 1, 0]]
    net = EposNet(2, 4, backbone=MOBILE, freeze_bn=True)
    out = net.forward_train(torch.rand(1, 3, 32, 32), torch.zeros(1, 8, 8, dtype=torch.long))
    assert out.frag_logits.shape == (0, 4) and out.frag_coords.shape == (0, 4, 3)
    assert out.frag_logits.requires_grad


def test_separable_aspp_and_decoder_and_channels_last():
    net = EposNet(2, 4, backbone=MOBILE, channels_last=False)
    for branch in [*net.aspp.convs[1:-1], *net.decoder]:  # atrous branches and decoder: depthwise, then pointwise
        depthwise, pointwise = branch[0], branch[3]
        assert depthwise.groups == depthwise.in_channels and depthwise.kernel_size == (3, 3)
        assert pointwise.kernel_size == (1, 1) and pointwise.out_channels == 256
    assert [b[0].dilation[0] for b in net.aspp.convs[1:-1]] == list(net.aspp_rates)
    dense = EposNet(2, 4, backbone=MOBILE, separable=False)
    assert dense.decoder[0][0].kernel_size == (3, 3) and dense.decoder[0][0].groups == 1
    # channels-last changes the memory layout only: the same weights give the same outputs
    fast = EposNet(2, 4, backbone=MOBILE, channels_last=True)
    fast.load_state_dict(net.state_dict())
    assert fast.decoder[0][0].weight.is_contiguous(memory_format=torch.channels_last)
    image = torch.rand(2, 3, 32, 48, dtype=torch.float64)
    a, b = net.double().eval()(image), fast.double().eval()(image)
    torch.testing.assert_close(a.obj_logits, b.obj_logits)
    torch.testing.assert_close(a.frag_coords, b.frag_coords)

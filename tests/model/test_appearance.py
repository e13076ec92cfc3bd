"""The decoupled appearance network: its NHWC weights give the NCHW network's map and gradients,
and a state dict round trip keeps the map."""

import torch

from triags.model.appearance import DecoupledAppearance


def _pair():
    torch.manual_seed(0)
    a = DecoupledAppearance(5)
    with torch.no_grad():  # a non-trivial embedding, so the map depends on the view
        a.embeddings.weight.normal_(0.0, 0.5)
    b = DecoupledAppearance(5)
    b.load_state_dict(a.state_dict())
    b.to(memory_format=torch.contiguous_format)
    return a, b


def test_weights_are_nhwc_and_give_the_nchw_map():
    a, b = _pair()
    assert a.conv_out1.weight.is_contiguous(memory_format=torch.channels_last)
    assert b.conv_out1.weight.is_contiguous()
    img = torch.rand(70, 100, 3, requires_grad=True)
    gt = torch.rand(70, 100, 3)
    outs = []
    for net in (a, b):
        m = net(img, 2)
        md = m.detach()
        assert md.shape == (64, 96, 3) and 0.0 < float(md.min()) and float(md.max()) < 1.0
        loss = net.l1(img, gt, 2)
        (g_img,) = torch.autograd.grad(loss, img, retain_graph=True)
        g_w = torch.autograd.grad(loss, net.conv1.weight)[0]
        outs.append((m.detach(), g_img, g_w))
    (m0, gi0, gw0), (m1, gi1, gw1) = outs
    assert (m0 - m1).abs().max() < 1e-6
    assert (m0 - a(img, 3).detach()).abs().max() > 1e-4  # the embedding matters
    for x, y in ((gi0, gi1), (gw0, gw1)):
        assert x.abs().max() > 0
        assert (x - y).abs().max() / x.abs().max() < 1e-4


def test_state_dict_round_trip_keeps_the_map():
    a, _ = _pair()
    c = DecoupledAppearance(5)
    c.load_state_dict(a.state_dict())
    img = torch.rand(40, 40, 3)
    with torch.no_grad():
        assert torch.equal(a(img, 1), c(img, 1))
    assert c.conv1.weight.is_contiguous(memory_format=torch.channels_last)

import pytest
import torch

from ppf_meam_train.nets import CompactNet, build_net, count_parameters, pad_to_stride


def test_compact_shapes_range_and_stride():
    net = build_net("compact").eval()
    assert net.stride == 8 and net.variant == "compact"
    x = torch.rand(2, 1, 40, 64)
    with torch.no_grad():
        y = net(x)
    assert y.shape == x.shape and float(y.min()) >= 0 and float(y.max()) <= 1
    assert torch.allclose(torch.sigmoid(net.logits(x)), y)
    assert count_parameters(net) < 200_000  # hundreds of KB as float32


def test_compact_config_rebuilds_the_same_net():
    net = build_net("compact", width=8, flat4=0, flat8=1, local_norm=False)
    again = build_net(**net.config())
    assert again.config() == net.config()
    again.load_state_dict(net.state_dict())


def test_paper_net_layout():
    net = build_net("paper").eval()
    convs = [m for m in net.modules() if isinstance(m, (torch.nn.Conv2d, torch.nn.ConvTranspose2d))]
    assert len(convs) == 23 and net.stride == 8
    assert sum(isinstance(m, torch.nn.ConvTranspose2d) for m in convs) == 3
    assert max(m.out_channels for m in convs) == 1024
    assert abs(count_parameters(net) - 44.8e6) < 0.1e6
    with torch.no_grad():
        y = net(torch.rand(1, 1, 16, 24))
    assert y.shape == (1, 1, 16, 24)


def test_unknown_variant_and_padding():
    with pytest.raises(ValueError, match="variant"):
        build_net("huge")
    with pytest.raises(ValueError):
        CompactNet(width=0)
    x, hw = pad_to_stride(torch.rand(1, 1, 13, 17), 8)
    assert x.shape[-2:] == (16, 24) and hw == (13, 17)


def test_the_compact_up_step_is_the_1x1_conv_and_depth_to_space_it_stands_for():
    import torch.nn.functional as F

    torch.manual_seed(1)
    net = build_net("compact", width=8, width8=12).eval()
    with torch.no_grad():
        net.up4.bias.normal_()  # a bias that differs per pixel of the 2 x 2 cell
        f8 = torch.relu(torch.randn(2, 12, 5, 7))
        assert torch.allclose(net._up(f8), F.pixel_shuffle(net.up4(f8), 2), atol=1e-5)
        w, b = CompactNet.up_of_transposed(CompactNet.up_transposed(net.up4.weight, net.up4.bias))
    assert torch.equal(w, net.up4.weight) and torch.equal(b, net.up4.bias)

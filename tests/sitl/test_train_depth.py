"""``python -m sitl train-depth``: its bad input, its data, and a few training steps (never a real run)."""

from __future__ import annotations

import numpy as np
import pytest

from sitl.depthnet.data import inverse_depth_target, render_frames
from sitl.depthnet.train import main, parse_seeds, to_network_input

TINY_HW = (70, 98)  # multiples of 14, small enough for a few steps on one thread


@pytest.mark.parametrize("argv, message", [
    (["--train-seeds", "7-3"], "seeds must be like"),
    (["--train-seeds", "100-101", "--val-seeds", "101"], "overlap: [101]"),
    (["--input", "240x320"], "multiples of 14"),
    (["--minutes", "0"], "--minutes must be > 0"),
])
def test_bad_arguments_exit_2_naming_the_problem(tmp_path, capsys, argv, message):
    assert main(["--out", str(tmp_path)] + argv) == 2
    assert message in capsys.readouterr().err


def test_seed_lists_parse():
    assert parse_seeds("100-103,7") == [7, 100, 101, 102, 103]


def test_rendered_frames_have_rover_and_copter_views_with_sky_and_near_ground():
    fs = render_frames([("forest", "medium", 100)], 12, TINY_HW, seed=3, copter_share=0.5)
    assert fs.bgr.shape == (12, *TINY_HW, 3) and fs.depth_m.shape == (12, *TINY_HW)
    assert 0 < fs.vehicle.sum() < 12  # both viewpoints drawn
    z = fs.depth_m.astype(np.float32)
    assert np.isnan(z).any() and np.nanmin(z) < 3.0  # some sky, some near surfaces
    t = inverse_depth_target(z)
    assert (t[np.isnan(z)] == 0).all() and np.all(t[~np.isnan(z)] > 0)


def test_a_few_steps_lower_the_loss_on_a_handful_of_frames():
    torch = pytest.importorskip("torch", reason="torch (the optional 'bench' extra) is not installed: "
                                                "the training smoke test needs it")
    from sitl.depthnet.net import DepthNet, depth_loss

    torch.manual_seed(0)
    torch.set_num_threads(1)
    fs = render_frames([("meadow", "easy", 101)], 4, TINY_HW, seed=1)
    x = torch.from_numpy(to_network_input(fs.bgr))
    y = torch.from_numpy(np.stack([inverse_depth_target(d) for d in fs.depth_m]))
    net = DepthNet()
    opt = torch.optim.Adam(net.parameters(), lr=2e-3)
    losses = []
    for _ in range(25):
        loss, parts = depth_loss(net(x), y)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert set(parts) == {"ssi", "grad", "scale_only", "abs"}
    assert np.mean(losses[-5:]) < 0.8 * np.mean(losses[:3])

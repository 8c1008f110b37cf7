import numpy as np
import torch

from v2r.nonrigid.field import DisplacementField, FieldSettings, positional_encoding, remove_rigid_part, rigid_part, warp


def _points(n=500, seed=0):
    return torch.as_tensor(np.random.default_rng(seed).uniform(-80, 120, (n, 3)))


def test_identity_at_start_and_seeded():
    x = _points().float()
    f = DisplacementField.for_points(x.numpy(), FieldSettings(), seed=3)
    assert torch.count_nonzero(f(x)) == 0
    a = DisplacementField.for_points(x.numpy(), FieldSettings(out_scale=1.0), seed=3)
    b = DisplacementField.for_points(x.numpy(), FieldSettings(out_scale=1.0), seed=3)
    c = DisplacementField.for_points(x.numpy(), FieldSettings(out_scale=1.0), seed=4)
    assert torch.equal(a(x), b(x)) and not torch.equal(a(x), c(x))
    assert a(x).abs().max() > 0


def test_normalisation_maps_the_box_into_unit_cube():
    x = _points().float()
    f = DisplacementField.for_points(x.numpy())
    xn = f.normalise(x)
    assert xn.abs().max() <= 1.0 + 1e-6 and xn.abs().max() > 0.99


def test_positional_encoding_shape_and_values():
    x = torch.tensor([[0.5, -0.25, 0.0]])
    pe = positional_encoding(x, 2)
    assert pe.shape == (1, 15)
    # per coordinate, the octaves in order: sin(π x), sin(2π x), then the cosines
    assert torch.allclose(pe[0, 3:9].reshape(3, 2)[:, 0], torch.sin(torch.pi * x[0]))
    assert torch.allclose(pe[0, 3:9].reshape(3, 2)[:, 1], torch.sin(2 * torch.pi * x[0]))
    assert torch.allclose(pe[0, 9:15].reshape(3, 2)[:, 0], torch.cos(torch.pi * x[0]))


def test_field_learns_a_displacement():
    torch.manual_seed(0)
    x = _points(300).float()
    target = 5.0 * torch.sin(x[:, :1] / 40.0).expand(-1, 3)
    f = DisplacementField.for_points(x.numpy(), FieldSettings(hidden=64, layers=2, first_omega0=10, omega0=10), 0)
    opt = torch.optim.Adam(f.parameters(), 1e-3)
    first = None
    for _ in range(150):
        loss = ((f(x) - target) ** 2).mean()
        first = first or loss.item()
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < 0.05 * first


def test_rigid_part_recovers_translation_and_small_rotation():
    x = _points(400).double()
    t = torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64)
    w = torch.tensor([0.01, 0.02, -0.015], dtype=torch.float64)
    c0 = x.mean(0)
    bump = torch.zeros_like(x)
    delta = t + torch.linalg.cross(w.expand_as(x), x - c0) + bump
    tt, ww, c = rigid_part(delta, x)
    assert torch.allclose(ww, w, atol=1e-10) and torch.allclose(tt, t, atol=1e-9)
    assert remove_rigid_part(delta, x, tt, ww, c).abs().max() < 1e-9


def test_warp():
    x = torch.eye(3, dtype=torch.float64)
    r = torch.tensor([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]], dtype=torch.float64)
    out = warp(x, torch.ones_like(x), torch.tensor(2.0, dtype=torch.float64), r, torch.tensor([0, 0, 10.0], dtype=torch.float64))
    assert torch.allclose(out[0], 2 * r @ torch.tensor([2.0, 1, 1], dtype=torch.float64) + torch.tensor([0, 0, 10.0], dtype=torch.float64))

import math

import numpy as np
import pytest
import torch

from v2r.nonrigid.losses import (
    TERMS, LossWeights, ViewTerms, chamfer_one_way, chamfer_symmetric, deformation_loss,
    distance_preservation_loss, knn_graph, nearest_neighbors, registration_loss, silhouette_loss,
    smoothness_loss,
)


def grid(n=5, pitch=10.0):
    g = np.stack(np.meshgrid(np.arange(n), np.arange(n), [0.0]), -1).reshape(-1, 3) * pitch
    return torch.tensor(g, dtype=torch.float64)


def brute_one_way(src, dst):
    return torch.cdist(src, dst).pow(2).min(1).values.mean()


def test_chamfer_hand_values():
    g = grid()
    up = g + torch.tensor([0, 0, 2.0], dtype=torch.float64)
    assert chamfer_one_way(up, g).item() == pytest.approx(4.0)
    assert chamfer_symmetric(up, g).item() == pytest.approx(8.0)
    # one-way: a subset is at 0 from the full set, not the reverse
    assert chamfer_one_way(g[:5], g).item() == 0.0
    assert chamfer_one_way(g, g[:5]).item() > 0.0
    # observation -> model: a far-away extra model point does not matter
    far = torch.cat([g, torch.tensor([[1e3, 0, 0]], dtype=torch.float64)])
    assert chamfer_one_way(up, far).item() == pytest.approx(4.0)
    assert chamfer_one_way(g[:0], g).item() == 0.0


def test_chamfer_matches_brute_force_values_and_gradients():
    gen = torch.Generator().manual_seed(0)
    a = (torch.rand(300, 3, generator=gen, dtype=torch.float64) * 50).requires_grad_()
    b = (torch.rand(200, 3, generator=gen, dtype=torch.float64) * 50).requires_grad_()
    kd = chamfer_symmetric(a, b)
    bf = brute_one_way(a, b) + brute_one_way(b, a)
    torch.testing.assert_close(kd, bf)
    ga, gb = torch.autograd.grad(kd, (a, b))
    ra, rb = torch.autograd.grad(bf, (a, b))
    torch.testing.assert_close(ga, ra)
    torch.testing.assert_close(gb, rb)
    j = nearest_neighbors(a, b)
    torch.testing.assert_close(j, torch.cdist(a, b).argmin(1))


def test_silhouette_loss_hand_value():
    pred = torch.tensor([[0.5, 0.9], [0.1, 0.2]], dtype=torch.float64)
    target = torch.tensor([[1, 1], [0, 0]], dtype=torch.bool)
    bce = -(math.log(0.5) + math.log(0.9) + math.log(0.9) + math.log(0.8)) / 4
    dice = 1 - 2 * (0.5 + 0.9) / ((0.5 + 0.9 + 0.1 + 0.2) + 2)
    assert silhouette_loss(pred, target).item() == pytest.approx(bce + dice, rel=1e-6)
    # a perfect prediction costs (almost) nothing
    assert silhouette_loss(target.double(), target).item() == pytest.approx(0.0, abs=1e-4)


def test_silhouette_loss_skips_ignored_pixels():
    pred = torch.tensor([[0.5, 0.9], [0.1, 0.2]], dtype=torch.float64)
    target = torch.tensor([[1.0, 1.0], [0.0, 0.0]], dtype=torch.float64)
    valid = torch.tensor([[True, True], [True, False]])
    ref = silhouette_loss(pred[valid], target[valid])
    assert silhouette_loss(pred, target, valid).item() == pytest.approx(ref.item())
    other = pred.clone()
    other[1, 1] = 0.99  # what happens under an instrument does not count
    assert silhouette_loss(other, target, valid).item() == pytest.approx(ref.item())
    assert silhouette_loss(other, target).item() != pytest.approx(ref.item())
    p = pred.clone().requires_grad_()
    silhouette_loss(p, target, valid).backward()
    assert p.grad[1, 1] == 0 and (p.grad[valid] != 0).all()


def test_deformation_and_smoothness_hand_values():
    delta = torch.tensor([[3.0, 4.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    assert deformation_loss(delta).item() == pytest.approx(25 / 3)
    knn = torch.tensor([[1], [0], [1]])  # edges 0-1, 1-0, 2-1
    assert smoothness_loss(delta, knn).item() == pytest.approx((25 + 25 + 0) / 3)
    # a translation is perfectly smooth
    assert smoothness_loss(torch.ones(3, 3) * 7, knn).item() == 0.0


def test_distance_preservation_hand_values():
    x = grid(3, 1.0)
    knn = knn_graph(x, 4)
    # a rigid motion preserves every distance
    r = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    assert distance_preservation_loss(x, x @ r.T + 5.0, knn).item() == pytest.approx(0.0, abs=1e-10)
    # scaling by 2 stretches each edge by its own length
    lengths = (x[knn] - x[:, None]).norm(dim=-1)
    assert distance_preservation_loss(x, 2 * x, knn).item() == pytest.approx((lengths**2).mean().item())


def test_knn_graph_matches_brute_force():
    gen = torch.Generator().manual_seed(1)
    p = torch.rand(100, 3, generator=gen, dtype=torch.float64) * 30
    knn = knn_graph(p, 6)
    assert knn.shape == (100, 6) and knn.dtype == torch.int64
    d = torch.cdist(p, p)
    d.fill_diagonal_(float("inf"))
    assert torch.equal(knn, d.argsort(1)[:, :6])
    # coincident points: still never itself
    q = torch.cat([p, p[:3]])
    kq = knn_graph(q, 4)
    assert not (kq == torch.arange(len(q))[:, None]).any()


def _views(seed=0):
    gen = torch.Generator().manual_seed(seed)
    out = []
    for _ in range(2):
        model = torch.rand(50, 3, generator=gen, dtype=torch.float64) * 40
        obs = model[:30] + torch.randn(30, 3, generator=gen, dtype=torch.float64)
        sil = torch.rand(6, 8, generator=gen, dtype=torch.float64)
        mask = torch.rand(6, 8, generator=gen) > 0.5
        out.append(ViewTerms(model, obs, model[:20], sil, mask))
    return out


def test_registration_loss_combines_the_terms():
    views = _views()
    gen = torch.Generator().manual_seed(3)
    x = torch.rand(40, 3, generator=gen, dtype=torch.float64) * 40
    delta = (torch.randn(40, 3, generator=gen, dtype=torch.float64)).requires_grad_()
    knn = knn_graph(x, 5)
    w = LossWeights()
    total, terms = registration_loss(views, x, delta, knn, w)
    assert set(terms) == set(TERMS)
    expected = {
        "l3d": np.mean([chamfer_one_way(v.observed, v.model).item() for v in views]),
        "vis": np.mean([chamfer_symmetric(v.visible, v.observed).item() for v in views]),
        "sil": np.mean([silhouette_loss(v.silhouette, v.mask).item() for v in views]),
        "deform": deformation_loss(delta).item(),
        "smooth": smoothness_loss(delta, knn).item(),
        "topo": distance_preservation_loss(x, x + delta, knn).item(),
    }
    for name, value in expected.items():
        assert terms[name].item() == pytest.approx(value), name
    assert total.item() == pytest.approx(sum(getattr(w, n) * v for n, v in expected.items()))
    total.backward()
    assert delta.grad is not None and delta.grad.abs().sum() > 0
    # the paper's defaults
    assert (w.l3d, w.vis, w.sil, w.deform, w.smooth, w.topo) == (0.5, 1.2, 1.0, 0.1, 0.1, 0.3)
    # weights are settings: zero a term and it drops out of the total
    t2, _ = registration_loss(views, x, delta, knn, LossWeights(vis=0.0))
    assert t2.item() == pytest.approx(total.item() - w.vis * expected["vis"])


def test_registration_loss_sym_3d_and_empty_visible_domain():
    views = _views()
    gen = torch.Generator().manual_seed(3)
    x = torch.rand(40, 3, generator=gen, dtype=torch.float64) * 40
    knn = knn_graph(x, 5)
    delta = torch.zeros(40, 3, dtype=torch.float64)
    _, sym = registration_loss(views, x, delta, knn, symmetric_3d=True)
    expected = np.mean([chamfer_symmetric(v.observed, v.model).item() for v in views])
    assert sym["l3d"].item() == pytest.approx(expected)
    _, one = registration_loss(views, x, delta, knn)
    assert sym["l3d"].item() > one["l3d"].item()
    # a view that sees nothing has no Lvis term
    empty = [ViewTerms(v.model, v.observed, v.visible[:0], v.silhouette, v.mask) for v in views]
    _, t = registration_loss([views[0], empty[1]], x, delta, knn)
    assert t["vis"].item() == pytest.approx(chamfer_symmetric(views[0].visible, views[0].observed).item())
    _, t = registration_loss(empty, x, delta, knn)
    assert t["vis"].item() == 0.0

"""A short human-readable summary of a case (``v2r check``)."""

from __future__ import annotations

import numpy as np

from ..io.case import Case


def describe_case(case: Case) -> list[str]:
    """Lines describing a loaded (hence valid) case: views, clouds, masks, extents, the preop
    frame's posterior when given, gt."""
    m = case.preop
    ext = np.ptp(m.vertices, axis=0)
    lines = [
        f"{case.path or case.name}: v2r-case/1, {len(case.views)} view(s), preop {len(m.vertices)} vertices / "
        f"{len(m.faces)} faces, extents {ext[0]:.1f} x {ext[1]:.1f} x {ext[2]:.1f} mm"
        + ("" if m.is_watertight else " (not watertight)"),
    ]
    for v in case.views:
        c = v.camera
        extras = [k for k, a in (("depth", v.depth), ("image", v.image), ("ignore", v.ignore)) if a is not None]
        z = v.points[:, 2]
        ign = "" if v.ignore is None else f", ignore {v.ignore.mean():.1%}"
        lines.append(
            f"  {v.name}: {c.width} x {c.height} px, f {c.fx:.1f} px, {len(v.points):,} points "
            f"(z {np.percentile(z, 5):.0f}-{np.percentile(z, 95):.0f} mm), mask {v.mask.mean():.1%} of the image{ign}"
            + (f", with {' + '.join(extras)}" if extras else ""))
    if case.posterior is not None:
        lines.append(f"  preop frame: posterior {np.round(case.posterior, 3).tolist()} (preop frame; the default "
                     "pipeline holds the liver's back there)")
    if case.gt is not None:
        from ..evaluation.metrics import seen_vertices
        from ..geometry.mesh import vertex_areas

        rigid = case.gt.transform.apply(m.vertices)
        defo = np.linalg.norm(case.gt.deformed - rigid, axis=1) / case.gt.transform.scale
        seen = seen_vertices(case.gt.deformed, m.faces, case.views)
        area = vertex_areas(m)
        lines.append(
            f"  ground truth: scale {case.gt.transform.scale:.3f}, deformation max {defo.max():.1f} mm / "
            f"mean {defo.mean():.1f} mm, visible fraction {area[seen].sum() / area.sum():.1%} of the surface "
            f"({seen.mean():.1%} of the vertices) seen in some view")
    return lines

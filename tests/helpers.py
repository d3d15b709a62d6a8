"""Independent recomputation of flight figures from recorded states (no flightlab code)."""

from __future__ import annotations

import itertools

import numpy as np


def recompute(mission_data, rec):
    """Separations, clearances and violation ticks from the recorded states, by hand: the ticks
    whose every state is trusted count (``violations``, the extremes), the others apart
    (``untrusted_violations``)."""
    ok = rec.estimate_ok.all(axis=1)
    out = _figures(mission_data, rec.state[ok])
    out["untrusted_violations"] = _figures(mission_data, rec.state[~ok])["violations"]
    out["untrusted_ticks"] = int((~ok).sum())
    return out


def _figures(mission_data, state):
    pos = state[..., :2]
    n = pos.shape[1]
    pairs = list(itertools.combinations(range(n), 2))
    seps = np.stack([np.hypot(*(pos[:, i] - pos[:, j]).T) for i, j in pairs], axis=1)
    c = mission_data["constraints"]
    out = {
        "min_sep": seps.min(initial=np.inf),
        "max_sep": seps.max(initial=-np.inf),
        "violations": {},
    }
    v = out["violations"]
    v["collision"] = (
        int((seps < c["collision"]["min_separation_m"]).any(axis=1).sum()) if c["collision"] else 0
    )
    v["connectivity"] = (
        int((seps > c["connectivity"]["max_separation_m"]).any(axis=1).sum())
        if c["connectivity"]
        else 0
    )
    obs = mission_data["obstacles"]
    if obs:
        clear = np.stack(
            [np.hypot(*(pos - o["centre"]).transpose(2, 0, 1)) - o["radius_m"] for o in obs], axis=2
        )
        out["min_clear"] = clear.min(initial=np.inf)
        v["obstacle"] = (
            int((clear < c["obstacle"]["clearance_m"]).any(axis=(1, 2)).sum())
            if c["obstacle"]
            else 0
        )
    else:
        v["obstacle"] = 0
    ws = mission_data["workspace"]
    m = c["boundary"]["margin_m"] if c["boundary"] else None
    if m is None:
        v["boundary"] = 0
    else:
        x, y = pos[..., 0], pos[..., 1]
        bad = (
            (x < ws["x"][0] + m)
            | (x > ws["x"][1] - m)
            | (y < ws["y"][0] + m)
            | (y > ws["y"][1] - m)
        )
        v["boundary"] = int(bad.any(axis=1).sum())
    return out

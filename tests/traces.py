"""What a rerun recording of the client holds, for the tests that read one back."""

from __future__ import annotations

import collections

#: Entities logged once per flush rather than once per slot.
PER_FLUSH = {"/league"}


def rows_per_entity(path) -> tuple[dict, set]:
    from rerun.chunk import RrdReader

    rows, static = collections.Counter(), set()
    for chunk in RrdReader(str(path)).store().stream():
        if chunk.is_static:
            static.add(chunk.entity_path)
        else:
            rows[chunk.entity_path] += chunk.num_rows
    return rows, static


def slot_rows(rows: dict) -> dict:
    """``rows`` without the entities logged once per flush."""
    return {e: n for e, n in rows.items() if e not in PER_FLUSH}


def expected_entities(labels, n_sensors) -> set:
    """The entities logged in every slot."""
    per_policy = ["aoi", "mse", "sq_error", "failure_probability", "outcome", "events",
                  "allocation/{}/image"]
    out = {"/" + e.format(p) if "{}" in e else f"/{e}/{p}" for e in per_policy for p in labels}
    out |= {"/csi/image", "/excess", "/slot_excess", "/avg_sum_mse", "/avg_sum_sq_error"}
    out |= {f"/state/s{n}/{p}" for n in range(n_sensors) for p in ["true", *labels]}
    return out

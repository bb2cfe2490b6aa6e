"""The reference's published numbers ([T] tables 5-11), from the one data file ``data/thesis_results.json``."""
from __future__ import annotations

import json
from functools import lru_cache
from importlib import resources

REFERENCE_RESOURCE = "thesis_results.json"

# Our metric for each reference table: (table key, metrics.json key, sub-key for x/y/z tables).
TABLE_METRICS = {
    "5_heave_rms_m_s2": "heave_rms",
    "6_pitch_rms_rad_s2": "pitch_rms",
    "7_roll_rms_rad_s2": "roll_rms",
    "8_iso2631_weighted_rms_cg_m_s2": "aw_cg",
    "9_iso2631_weighted_rms_seat_m_s2": "aw_seat",
    "10_worst_tire_load_rms_kN": "dtl_rms_max_kN",
    "11_worst_rattlespace_pct": "rattlespace_max_pct",
}


@lru_cache(maxsize=1)
def load_reference() -> dict:
    text = resources.files("hil.data").joinpath(REFERENCE_RESOURCE).read_text("utf-8")
    return json.loads(text)


def reference_value(table: str, case: str, controller: str):
    """The reference's number (a float, an {x, y, z} dict, or None where [T] gives none)."""
    return load_reference()["tables"].get(table, {}).get(case, {}).get(controller)

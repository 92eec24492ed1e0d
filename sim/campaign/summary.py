"""A campaign's table: per arm success, collisions (classified), h < 0, clearance and time to goal."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from sim.campaign.settings import SWEEP, CampaignSettings


def mark_blocked(results: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Set every run's ``blocking`` from its trial's :data:`SWEEP` (``blocked_by`` not empty).

    Trials without a sweep keep ``blocking`` = a blocker was placed (``blocker_placed``).
    """
    blocked = {r["trial"]: bool(r["blocked_by"]) for r in results if r["arm"] == SWEEP}
    out = []
    for r in results:
        r = dict(r)
        if r["trial"] in blocked:
            r["blocking"] = blocked[r["trial"]]
        out.append(r)
    return out


def summarize(
    results: Sequence[dict[str, Any]], arms: Sequence[str], s: CampaignSettings, trials: int, seed: int
) -> dict[str, Any]:
    """Per arm: success, collision, h < 0 and unprotected-contact rates, clearance, time to goal.

    Blocked trials are those whose :data:`SWEEP` reached an obstacle (:func:`mark_blocked`);
    collisions are split by whether the obstacle had an h_i in the cycle before the contact.
    """
    per_arm = {}
    for arm in arms:
        rs = [r for r in results if r["arm"] == arm]
        n = len(rs)
        blocking = [r for r in rs if r["blocking"]]
        free = [r for r in rs if not r["blocking"]]
        success = [r for r in rs if r["converged"] and r["collisions"] == 0]
        times = [r["time_to_goal_s"] for r in success if math.isfinite(r["time_to_goal_s"])]
        clear = [r["min_clearance_m"] for r in rs]
        per_arm[arm] = {
            "trials": n,
            "success_rate": len(success) / n if n else math.nan,
            "collision_rate": sum(r["collisions"] > 0 for r in rs) / n if n else math.nan,
            "collision_rate_blocking": (
                sum(r["collisions"] > 0 for r in blocking) / len(blocking) if blocking else math.nan
            ),
            "collision_rate_free": sum(r["collisions"] > 0 for r in free) / len(free) if free else math.nan,
            "trials_min_h_below_0": sum(r["min_h"] < 0 for r in rs),
            "trials_contact_with_h_nonnegative": sum(
                r["collisions"] > 0 and r["min_h"] >= 0 for r in rs
            ),
            "blocked_trials_collided": sum(r["collisions"] > 0 for r in blocking),
            "free_trials_collided": sum(r["collisions"] > 0 for r in free),
            "collisions_with_h": sum(r.get("collisions_with_h", 0) for r in rs),
            "collisions_without_h": sum(r.get("collisions_without_h", 0) for r in rs),
            "trials_collision_with_h": sum(r.get("collisions_with_h", 0) > 0 for r in rs),
            "trials_collision_only_without_h": sum(
                r["collisions"] > 0 and r.get("collisions_with_h", 0) == 0 for r in rs
            ),
            "min_clearance_m": min(clear) if clear else math.nan,
            "median_min_clearance_m": float(np.median(clear)) if clear else math.nan,
            "median_time_to_goal_s": float(np.median(times)) if times else math.nan,
        }
    return {
        "trials": trials, "seed": seed,
        "blocking_trials": sum(r["blocking"] for r in results if r["arm"] == arms[0]),
        "blocker_placed_trials": sum(
            r.get("blocker_placed", r["blocking"]) for r in results if r["arm"] == arms[0]
        ),
        "resolution_px": [round(640 * s.scale), round(480 * s.scale)],
        "note": (
            f"rendered at {round(640 * s.scale)}x{round(480 * s.scale)} with the intrinsics, y_xi, y_d2, "
            "lambda, B and K scaled to match the 640x480 task"
        ),
        "arms": per_arm,
    }


def _pct(x: float) -> str:
    return "–" if math.isnan(x) else f"{x:.0%}"


def _num(x: float, digits: int) -> str:
    return "–" if math.isnan(x) else f"{x:.{digits}f}"


def markdown_table(table: dict[str, Any]) -> str:
    """The campaign table as Markdown."""
    lines = [
        f"Campaign: {table['trials']} trials (seed {table['seed']}); a blocker was placed on the "
        f"predicted unfiltered path in {table['blocker_placed_trials']}, and an obstacle blocks the way "
        f"(the unfiltered arm's swept gripper, camera and flange reach it) in {table['blocking_trials']}; "
        f"{table['note']}.",
        "",
        "| arm | success | collisions | blocked trials collided | free trials collided | trials min h < 0 | "
        "collisions with h (in view) / without h | min clearance [m] | median min clearance [m] | "
        "median time to goal [s] |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    nb = table["blocking_trials"]
    nf = table["trials"] - nb
    for arm, a in table["arms"].items():
        lines.append(
            f"| {arm} | {_pct(a['success_rate'])} | {_pct(a['collision_rate'])} | "
            f"{a['blocked_trials_collided']} of {nb} | {a['free_trials_collided']} of {nf} | "
            f"{a['trials_min_h_below_0']} | {a['collisions_with_h']} / {a['collisions_without_h']} | "
            f"{_num(a['min_clearance_m'], 4)} | {_num(a['median_min_clearance_m'], 4)} | "
            f"{_num(a['median_time_to_goal_s'], 2)} |"
        )
    return "\n".join(lines) + "\n"

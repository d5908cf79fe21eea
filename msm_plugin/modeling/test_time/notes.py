"""Notes of the test-time stages: what a stage says about a frame when it removes most of what
the network found, or cannot run (no table plane), so that the pipeline never drops everything
without saying so.

A note is a plain dict of strings ``{"stage", "reason", "message"}``: ``stage`` the stage
("zoom_in", "edges", "table", "final_edges"), ``reason`` a short machine-readable code
(:data:`REASONS`), ``message`` one sentence with the numbers. The TestTimeWrapper puts a
frame's notes in its output dict (``"notes"``), the Predictor in ``Prediction.notes``,
msm-segment in ``<stem>-instances.json`` and one warning line each.
"""
from typing import Dict, List

__all__ = ["MOST_DROPPED", "REASONS", "drops_most", "dropped_ids_note", "make_note"]

# A stage "drops most" of the objects it received when it drops more than this share of them
# (more than half): the one rule every stage's note follows.
MOST_DROPPED = 0.5

REASONS = {
    "no_plane": "the table refiner found no table plane in the depth: the masks are left unrefined",
    "plane_explains_few_objects": "at most half of the objects stand on the plane taken for the table "
                                  "(a box face, a wall, a table that is not flat)",
    "dropped_most_objects": "the stage dropped more than half of the objects it received",
    "kept_learned_masks": "the table refiner would have dropped more than half of the objects it received "
                          "(the depth explains few of them): it kept the learned stages' masks unrefined",
}


def make_note(stage: str, reason: str, message: str) -> Dict[str, str]:
    """One note; ``reason`` is one of :data:`REASONS`."""
    if reason not in REASONS:
        raise ValueError(f"unknown note reason {reason!r}; expected one of {sorted(REASONS)}")
    return {"stage": str(stage), "reason": reason, "message": str(message)}


def drops_most(received: int, dropped: int) -> bool:
    """Whether dropping ``dropped`` of ``received`` objects is dropping most of them."""
    return received > 0 and dropped > MOST_DROPPED * received


def dropped_ids_note(stage: str, received: int, kept: int, what: str) -> List[Dict[str, str]]:
    """[a "dropped_most_objects" note] when a stage that kept ``kept`` of ``received`` objects
    dropped most of them, else []. ``what``: the stage, as the message names it."""
    dropped = received - kept
    if not drops_most(received, dropped):
        return []
    return [make_note(stage, "dropped_most_objects", f"{what} dropped {dropped} of the {received} objects it "
                      "received")]

"""The pipeline's failure types: each carries a machine-readable code and a reason a person can act on.

`process()` turns every one of them into ``report.json`` (``status: "failed"``, ``failure.code``,
``failure.reason``) so a job fails with a clear reason instead of a crash or, worse, a silent wrong map.
"""

from __future__ import annotations

from ..core.errors import SlopemapError


class PipelineError(SlopemapError):
    """A flight that cannot be turned into a trustworthy map; `code` names the cause."""

    code = "pipeline_error"

    def __init__(self, reason: str, *, code: str | None = None, details: dict | None = None):
        super().__init__(reason)
        self.reason = reason
        if code is not None:
            self.code = code
        self.details = dict(details or {})

    def to_json_dict(self) -> dict:
        return {"code": self.code, "reason": self.reason, "details": self.details}


class InputError(PipelineError):
    """The flight record, image folder or a side file is missing, unreadable or inconsistent."""

    code = "bad_input"


class LayoutError(InputError):
    """The marker layout file does not follow the format (the message names the key)."""

    code = "bad_marker_layout"


class AttitudeError(PipelineError):
    """No trustworthy machine attitude: no stationary stretch, or the machine moved."""

    code = "no_attitude"


class ReconstructionError(PipelineError):
    """SfM did not produce a usable model (too few images registered, no matches...)."""

    code = "reconstruction_failed"


class MarkerError(PipelineError):
    """Markers not seen, not triangulated, or inconsistent with the layout."""

    code = "markers_failed"


class ChangeError(PipelineError):
    """Two flights' maps cannot be compared: not a map, no overlap, or an untrustworthy alignment."""

    code = "change_failed"

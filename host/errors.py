"""The workstation's exception tree; socket and HTTP errors are translated at the client boundary.

    HostError
    └── SyncError                    (pulling sessions from a gripper failed)
        ├── TransferError            (a request or download broke off: refused, reset, timed out, cut short)
        │   └── ChecksumMismatch     (a download's size or sha256 differs from the manifest's: never accepted)
        ├── RemoteError              (the gripper answered with an error status; `status` holds it)
        ├── HostDiskFull             (ENOSPC/EDQUOT on the host; the partial download is kept)
        └── SyncInterrupted          (Ctrl-C or a stop request; partial downloads are kept for the next run)

`TransferError` (and a 5xx `RemoteError`) are worth retrying; the others are not.
"""

from __future__ import annotations


class HostError(Exception):
    """Base of every error the workstation code raises on purpose."""


class SyncError(HostError):
    """Syncing sessions from a gripper failed."""


class TransferError(SyncError):
    """A request or a download broke off (connection refused or reset, timeout, body cut short)."""


class ChecksumMismatch(TransferError):
    """The downloaded bytes do not match the manifest's size and sha256; they were thrown away."""


class RemoteError(SyncError):
    """The gripper answered with an HTTP error status."""

    def __init__(self, message: str, status: int) -> None:
        super().__init__(message)
        self.status = status

    @property
    def retryable(self) -> bool:
        """Server-side trouble (5xx) may pass; 4xx answers (token, missing session, conflict) will not."""
        return self.status >= 500


class HostDiskFull(SyncError):
    """The host's disk (or quota) is full; the message names the folder and the space still needed."""


class SyncInterrupted(SyncError):
    """The sync was stopped (Ctrl-C); what was downloaded so far is kept as partial files."""


# Deployment (issue 7): the robot side.
#
#     HostError
#     └── DeployError                (deploying a policy on the FR3 or its MuJoCo twin failed)
#         ├── SimError               (the MuJoCo scene could not be built or went unstable)
#         ├── RobotError             (the real arm refused a command or the connection to it failed)
#         ├── InferenceError         (the inference server answered wrongly or not at all)
#         │   └── ServerUnavailable  (no connection after the client's retries)
#         └── SafetyStop             (a safety rule stopped the arm; `reason` is a StopReason)


class DeployError(HostError):
    """Deploying a policy on the FR3 or on its simulation failed."""


class SimError(DeployError):
    """The MuJoCo scene could not be built (missing assets, MuJoCo warnings) or the simulation diverged."""


class RobotError(DeployError):
    """The real arm (franky / libfranka) refused a command or lost the connection."""


class InferenceError(DeployError):
    """The inference server answered with an error, a malformed message or a wrong shape."""


class TransientInferenceError(InferenceError):
    """One request failed in a way the next may not (no reply within the deadline, a connection dropped and
    reopened): the loop skips that chunk and keeps executing the plan it has; its watchdog holds, then stops."""


class ServerUnavailable(InferenceError):
    """The inference server could not be reached within the client's reconnection budget."""


class SafetyStop(DeployError):
    """A safety rule stopped the arm. `reason` names the rule (a polyumi.host.deploy.safety.StopReason value)."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"safety stop ({reason}): {detail}")
        self.reason = reason
        self.detail = detail

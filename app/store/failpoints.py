"""Named points in a writer's phases where a test can stop it, to prove a crash there loses nothing.

``SIMPLACE_FAILPOINT=<phase>[:<action>]`` makes the writer that reaches ``phase`` die by SIGKILL (``kill``,
the default), raise (``raise``) or pause (``sleep=<seconds>``, to hold the writer lock while another writer
starts). Unset, a failpoint costs one dictionary lookup. The phases, in the order a change reaches them:

- ``rows``: every row of the new version written and checkpointed;
- ``statistics``: the set-wide statistics and calibration computed;
- ``calibration``: a camera calibration measured again on the changed set;
- ``files``: the derived files and the manifest written into ``versions/<N>.partial``;
- ``publication``: the version renamed into ``versions/<N>``, CURRENT not yet switched;
- ``current``: CURRENT switched, before pruning and the lock's release.
"""

from __future__ import annotations

import os
import signal
import time

FAILPOINT_ENV = "SIMPLACE_FAILPOINT"
PHASES = ("rows", "statistics", "calibration", "files", "publication", "current")


class FailpointError(RuntimeError):
    """Raised at a failpoint whose action is ``raise``."""


def failpoint(phase: str) -> None:
    spec = os.environ.get(FAILPOINT_ENV)
    if not spec:
        return
    name, _, action = spec.partition(":")
    if name != phase:
        return
    if action.startswith("sleep="):
        time.sleep(float(action.removeprefix("sleep=")))
    elif action == "raise":
        raise FailpointError(f"failpoint {phase} reached")
    else:
        os.kill(os.getpid(), signal.SIGKILL)

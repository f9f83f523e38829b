"""The one root of the errors a user can act on (bad input, missing file, wrong index).

Every layer raises a subclass with a message that says what to send or do instead; the CLI prints
it, the API maps it to a status in one place. Anything else is a bug and surfaces as such.
"""

from __future__ import annotations


class UserError(Exception):
    """An error caused by what the caller gave (not a bug). ``code`` is a stable machine name."""

    code: str = "bad_request"

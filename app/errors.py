"""The one root of the errors a user can act on (bad input, missing file, wrong index).

Every layer raises a subclass with a message that says what to send or do instead; the CLI prints
it, the API maps it to a status in one place. Anything else is a bug and surfaces as such.
"""

from __future__ import annotations


class UserError(Exception):
    """An error caused by what the caller gave (not a bug). ``code`` is a stable machine name."""

    code: str = "bad_request"


#: The commands' exit statuses (docs/API.md lists them): 0 every output written; 1 a check failed (`index
#: verify`); 2 a usage or input error, nothing done; 3 done, but some inputs were refused (the count is
#: printed); 75 the index is being changed by another writer (EX_TEMPFAIL: try again); 130 interrupted;
#: 141 the reader of the output went away.
EXIT_SOME_REFUSED = 3
EXIT_BUSY = 75

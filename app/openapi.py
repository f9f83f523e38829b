"""Print the service's OpenAPI document (the committed openapi.json is this output): python -m app.openapi"""

from __future__ import annotations

import json

from app.main import create_app
from app.settings import Settings


def document() -> str:
    return json.dumps(create_app(Settings(auth="off")).openapi(), indent=2) + "\n"


if __name__ == "__main__":
    print(document(), end="")

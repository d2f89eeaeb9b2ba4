"""The one reader of a child process's JSON-lines stdout (pipeline child, feature and in-flight
workers, the change step): each line that is a JSON object, in order; anything else is skipped.

The children also print library noise and may die mid-line, so a line that is not an object is not
an error. Lives in core because both the pipeline (its workers' children) and the daemon read them."""

from __future__ import annotations

import json
from collections.abc import Iterable, Iterator


def json_messages(lines: Iterable[str]) -> Iterator[dict]:
    for line in lines:
        try:
            msg = json.loads(line)
        except ValueError:
            continue
        if isinstance(msg, dict):
            yield msg

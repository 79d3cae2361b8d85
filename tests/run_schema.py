"""Check a run directory's ``summary.json`` against ``docs/run-directory.schema.json``.

Called by the tests that already run each command (demo, compare, infer, session), on the run
directories they made, so the schema check costs no extra run.
"""

import json
from functools import cache
from pathlib import Path

import jsonschema

from probgrasp.rundir import RunDir

SCHEMA = Path(__file__).resolve().parents[1] / "docs" / "run-directory.schema.json"


@cache
def validator() -> jsonschema.Draft202012Validator:
    schema = json.loads(SCHEMA.read_text())
    jsonschema.Draft202012Validator.check_schema(schema)
    return jsonschema.Draft202012Validator(schema, format_checker=jsonschema.FormatChecker())


def assert_valid_summary(run_dir, kind: str) -> dict:
    """The run's summary, after checking it against the schema and that its kind is ``kind``."""
    run = RunDir(run_dir)
    summary = json.loads(run.summary_file.read_text())
    errors = sorted(validator().iter_errors(summary), key=lambda e: list(e.absolute_path))
    assert not errors, "\n".join(f"{'/'.join(map(str, e.absolute_path))}: {e.message}" for e in errors)
    assert run.kind() == kind
    return summary

"""``trirod tare-map``: bad options and an unreachable server are one clear line, no traceback."""

from __future__ import annotations

import pytest

from app.cli import main


@pytest.mark.parametrize("argv, code, text", [
    (["survey", "--per-axis", "1"], 2, "--per-axis: 2 to 8"),
    (["survey", "--span-deg", "90"], 2, "--span-deg"),
    (["show"], 1, "127.0.0.1:9"),
    (["clear"], 1, "127.0.0.1:9"),
])
def test_bad_options_and_a_server_that_is_not_there_are_said_plainly(argv, code, text, capsys) -> None:
    assert main(["tare-map", *argv, "--url", "http://127.0.0.1:9"]) == code
    err = capsys.readouterr().err
    assert text in err and "Traceback" not in err

"""``lunapipe --version`` and the help texts (issue 23): plain words, one example per command."""

from __future__ import annotations

import re
import subprocess

import pytest

from pipeline import __version__
from pipeline.cli import EXAMPLES, _parser, main


def test_version_names_the_package_and_the_commit(capsys):
    with pytest.raises(SystemExit) as ex:
        main(["--version"])
    assert ex.value.code == 0
    out = capsys.readouterr().out.strip()
    head = subprocess.run(["git", "rev-parse", "--short=12", "HEAD"], capture_output=True, text=True)
    assert out.startswith(f"lunapipe {__version__} (git commit ")
    if head.returncode == 0:            # a git checkout: the commit it is at
        assert head.stdout.strip() in out, out


@pytest.mark.parametrize("cmd", [None, *EXAMPLES])
def test_help_is_plain_words_with_an_example(cmd, capsys):
    with pytest.raises(SystemExit) as ex:
        main(["--help"] if cmd is None else [cmd, "--help"])
    assert ex.value.code == 0
    text = capsys.readouterr().out
    assert "``" not in text and not re.search(r":(func|class|mod):`", text), text
    if cmd is None:
        assert all(f" {k} " in text for k in EXAMPLES) and "Exit codes" in text
    else:
        assert "example:" in text and f"{_parser().prog} {cmd} " in text

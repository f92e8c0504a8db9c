"""The library logs instead of printing; roa_gym.log.enable shows the lines once, on the current stdout."""

from __future__ import annotations

import ast
import logging
from pathlib import Path

import roa_gym
from roa_gym.log import ROOT, enable, progress_safe

PACKAGE = Path(roa_gym.__file__).parent
#: The command line prints its own output; every other module goes through logging.
PRINTS_ALLOWED = {"cli.py"}


def test_no_print_calls_outside_the_cli():
    found = []
    for path in sorted(PACKAGE.rglob("*.py")):
        if path.name in PRINTS_ALLOWED:
            continue
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "print":
                found.append(f"{path.relative_to(PACKAGE)}:{node.lineno}")
    assert found == [], f"print() in library modules (use logging.getLogger(__name__)): {found}"


def test_enable_shows_library_lines_once_on_stdout(capsys):
    logger = logging.getLogger(ROOT)
    saved = (list(logger.handlers), logger.level, logger.propagate)
    try:
        logger.handlers = []
        logger.setLevel(logging.NOTSET)
        logging.getLogger("roa_gym.train").info("hidden before enable")
        enable()
        enable()  # idempotent: still one handler
        logging.getLogger("roa_gym.train").info("shown after enable")
        with progress_safe():
            logging.getLogger("roa_gym.callbacks").info("shown under progress bars")
        out = capsys.readouterr().out.splitlines()
        assert out == ["shown after enable", "shown under progress bars"]
        assert len(logger.handlers) == 1 and logger.propagate is False
    finally:
        logger.handlers, logger.level, logger.propagate = saved


def test_enable_leaves_an_application_handler_alone(capsys):
    logger = logging.getLogger(ROOT)
    saved = (list(logger.handlers), logger.level, logger.propagate)
    records: list[str] = []

    class Collect(logging.Handler):
        def emit(self, record):
            records.append(record.getMessage())

    try:
        logger.handlers = [Collect()]
        logger.setLevel(logging.INFO)
        enable()
        logging.getLogger("roa_gym.distill").info("to the application")
        assert records == ["to the application"]
        assert capsys.readouterr().out == ""
        assert len(logger.handlers) == 1
    finally:
        logger.handlers, logger.level, logger.propagate = saved

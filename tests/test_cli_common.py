"""What every ``logosp`` subcommand shares: its --help with examples, lists written one
way, ``--device auto``, ``--log-level`` and the logging it configures."""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import subprocess
import sys

import pytest

from logosp.cli import _COMMANDS, build_parser, main
from logosp.cli._common import comma_list, help_text
from logosp.exceptions import InputError
from logosp.utils.device import resolve_device
from logosp.utils.log import configure_logging


@pytest.mark.parametrize("name", _COMMANDS)
def test_every_help_shows_its_examples(name, capsys):
    with pytest.raises(SystemExit) as e:
        main([name, "--help"])
    assert e.value.code == 0
    text = capsys.readouterr().out
    doc = importlib.import_module(f"logosp.cli.{name}").__doc__
    rest = doc.strip().partition("\n\n")[2]
    # Every example line of the docstring, as written there (the layout is kept).
    examples = [ln.strip() for ln in rest.splitlines() if ln.strip().startswith("logosp ")]
    assert examples or name == "train", name
    for line in examples:
        assert help_text(line) in text, (name, line)
    # The rest of the docstring too (its last paragraph), and the shared options.
    last = help_text(rest.rsplit("\n\n", 1)[-1]).split()
    assert " ".join(last) in " ".join(text.split()), name
    assert "--log-level" in text and "``" not in text and "::\n" not in text


def test_help_text_drops_markup():
    assert help_text("Example::\n\n    ``x`` and :class:`~a.b.C`, :func:`a.f`") == \
        "Example:\n\n    x and C, a.f"


def test_comma_list():
    assert comma_list("a,b") == ["a", "b"]
    assert comma_list(" a , b,,a ") == ["a", "b"]
    assert comma_list("scene0000_00") == ["scene0000_00"]
    with pytest.raises(argparse.ArgumentTypeError, match="comma-separated"):
        comma_list(" , ")


def test_every_list_option_is_comma_separated():
    parser = build_parser()
    argv = {"prepare": ["scannet", "--root", "r", "--out", "o"],
            "features": ["demo", "--store", "s"],
            "superpoints": ["--store", "s"],
            "evaluate": ["ck", "--store", "s"],
            "predict": ["ck", "--store", "s", "--out", "o"]}
    for name, args in argv.items():
        ns = parser.parse_args([name, *args, "--scenes", "a,b"])
        assert ns.scenes == ["a", "b"], name
        # One argument: a second word is not a scene (it would swallow a positional).
        with pytest.raises(SystemExit):
            parser.parse_args([name, *args, "--scenes", "a", "b"])


def test_device_defaults_to_auto_everywhere():
    parser = build_parser()
    for name, args in {"features": ["demo", "--store", "s"],
                       "evaluate": ["ck", "--store", "s"],
                       "predict": ["ck", "--store", "s", "--out", "o"],
                       "view": ["src", "--out", "p.html"]}.items():
        assert parser.parse_args([name, *args]).device == "auto", name


def test_resolve_device():
    import torch

    assert resolve_device("auto") == ("cuda" if torch.cuda.is_available() else "cpu")
    assert resolve_device(None, cuda_available=False) == "cpu"
    assert resolve_device("AUTO", cuda_available=True) == "cuda"
    # Explicit devices as written: a Ray job's GPUs may be on the workers only.
    assert resolve_device("cuda:1", cuda_available=False) == "cuda:1"
    assert resolve_device("cpu", cuda_available=True) == "cpu"
    with pytest.raises(InputError, match="device: expected"):
        resolve_device("gpu0")


def test_log_level_before_or_after_the_subcommand():
    parser = build_parser()
    assert parser.parse_args(["train", "c.yaml"]).log_level == "INFO"
    assert parser.parse_args(["--log-level", "debug", "train", "c.yaml"]).log_level == "DEBUG"
    assert parser.parse_args(["train", "c.yaml", "--log-level", "ERROR"]).log_level == "ERROR"
    assert parser.parse_args(["--log-level", "ERROR", "train", "c.yaml",
                              "--log-level", "WARNING"]).log_level == "WARNING"
    with pytest.raises(SystemExit):
        parser.parse_args(["--log-level", "LOUD", "train", "c.yaml"])


@pytest.fixture
def restore_logosp_logger():
    logger = logging.getLogger("logosp")
    handlers, level = list(logger.handlers), logger.level
    # A Ray session started in this test process by an earlier test (``ray_local``) left
    # Ray's stderr handler on the root logger; what the CLI's own handler prints is checked
    # here, and the CLI's driver drops Ray's (test_ray_init_adds_no_second_line below).
    root = logging.getLogger()
    ray_handlers = [h for h in root.handlers if type(h) is logging.StreamHandler]
    for h in ray_handlers:
        root.removeHandler(h)
    yield logger
    logger.handlers[:] = handlers
    logger.setLevel(level)
    for h in ray_handlers:
        root.addHandler(h)


def test_configure_logging_one_line_per_record(restore_logosp_logger, capsys):
    configure_logging("INFO")
    configure_logging("DEBUG")  # again: replaces its handler, never prints a record twice
    assert sum(getattr(h, "_logosp_cli", False) for h in restore_logosp_logger.handlers) == 1
    log = logging.getLogger("logosp.data")
    log.debug("two\nlines, %d %%", 50)
    try:
        raise ValueError("bad\nvalue")
    except ValueError:
        log.exception("read failed")
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 2, err
    assert err[0].endswith("DEBUG logosp.data: two | lines, 50 %")
    assert err[1].endswith("ERROR logosp.data: read failed (ValueError: bad | value)")
    assert "Traceback" not in "\n".join(err) and ".py" not in "\n".join(err)
    configure_logging("warning")
    log.info("hidden")
    log.warning("shown")
    assert capsys.readouterr().err.splitlines()[-1].endswith("WARNING logosp.data: shown")
    with pytest.raises(ValueError, match="DEBUG, INFO, WARNING, ERROR"):
        configure_logging("LOUD")


def test_cli_log_level_configures_the_logosp_logger(restore_logosp_logger, tmp_path, capsys):
    # A command that fails at once still configured logging first.
    assert main(["--log-level", "ERROR", "train", str(tmp_path / "none.yaml")]) == 2
    assert restore_logosp_logger.level == logging.ERROR
    assert main(["train", str(tmp_path / "none.yaml"), "--log-level", "DEBUG"]) == 2
    assert restore_logosp_logger.level == logging.DEBUG
    assert "config file not found" in capsys.readouterr().err


@pytest.mark.ray
def test_ray_init_adds_no_second_line_to_the_cli_output(ray_local):
    """Ray's logging config puts a stderr handler on the driver's root logger; under the
    command line's own handler every logosp warning was printed twice (once in Ray's
    format). One line each, in a fresh driver connected to the test cluster."""
    code = ("import logging\n"
            "from logosp.utils.log import configure_logging\n"
            "from logosp.distributed import init_ray\n"
            "configure_logging('INFO')\n"
            "init_ray()\n"
            "log = logging.getLogger('logosp.data')\n"
            "log.warning('w-%d', 1)\n"
            "log.info('i-%d', 2)\n"
            "logging.getLogger('other').warning('o-%d', 3)\n")
    env = {**os.environ, "RAY_ADDRESS": ray_local.get_runtime_context().gcs_address}
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    lines = r.stderr.splitlines()
    assert sum("w-1" in ln for ln in lines) == 1 and sum("i-2" in ln for ln in lines) == 1
    assert any(ln.endswith("WARNING logosp.data: w-1") for ln in lines), lines
    assert sum("o-3" in ln for ln in lines) == 1, lines  # other libraries' warnings still show

"""The command line as a whole: help for every subcommand, one-line errors."""

import argparse
import subprocess
import sys

import pytest

from cellmap import cli


def _subcommands(parser: argparse.ArgumentParser, prefix=()):
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            helps = {a.dest: a.help for a in action._choices_actions}
            for name, child in action.choices.items():
                yield prefix + (name,), helps.get(name), child
                yield from _subcommands(child, prefix + (name,))


SUBCOMMANDS = list(_subcommands(cli.build_parser()))


def test_every_subcommand_has_one_line_help():
    assert SUBCOMMANDS, "no subcommands registered"
    for path, help_text, _ in SUBCOMMANDS:
        assert help_text and "\n" not in help_text, f"{' '.join(path)} lacks a one-line help"


@pytest.mark.parametrize("path", [p for p, _, _ in SUBCOMMANDS], ids=lambda p: " ".join(p))
def test_subcommand_help_exits_zero(path, capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main([*path, "--help"])
    assert exc.value.code == 0
    assert "usage: cellmap" in capsys.readouterr().out


def test_unknown_subcommand_is_one_line_usage_error():
    proc = subprocess.run([sys.executable, "-m", "cellmap.cli", "no-such-command"], capture_output=True, text=True)
    assert proc.returncode == 2
    assert len(proc.stderr.strip().splitlines()) == 1
    assert "invalid choice" in proc.stderr


def _command_parser(name):
    return next(child for path, _, child in SUBCOMMANDS if path == (name,))


def test_library_errors_name_parameters_and_the_cli_says_them_as_flags():
    from cellmap.cache import CacheError, ResultCache
    from cellmap.calibration import CalibrationError, check_options
    from cellmap.core.scene import ParameterError, shape_from_arguments

    calibrate = _command_parser("calibrate")
    cases = [(lambda: check_options(dim=2, mesh="bogus", fidelity="auto", tolerance=0.01), CalibrationError,
              "--mesh 'bogus' is not a level"),
             (lambda: check_options(dim=2, mesh=None, fidelity="auto", tolerance=0.01, distances_um=[21.0, 21.0]),
              CalibrationError, "--distances-um lists 21 µm twice"),
             (lambda: ResultCache(""), CacheError, "expected a folder as --cache-dir (or $CELLMAP_CACHE_DIR)")]
    for call, kind, said in cases:
        with pytest.raises(kind) as caught:
            call()
        assert "--" not in str(caught.value), "a library message names no flag"
        assert said in cli._in_flag_terms(str(caught.value), caught.value, calibrate)
    with pytest.raises(ParameterError) as caught:
        shape_from_arguments("custom", cell_height_um=3.0)
    assert cli._in_flag_terms(str(caught.value), caught.value, _command_parser("simulate")) == (
        "--shape custom needs --cell-footprint-radius-um and --cell-height-um")


def test_a_parameter_name_inside_a_path_is_left_alone():
    from cellmap.cache import CacheError

    exc = CacheError("the cache folder /root/cache/root.d is a file; expected a folder as root", parameters=("root",))
    assert cli._in_flag_terms(str(exc), exc, _command_parser("calibrate")) == (
        "the cache folder /root/cache/root.d is a file; expected a folder as --cache-dir")


def _run_command(code: str, tmp_path):
    return subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=120)


def test_the_command_leaves_with_main_s_code_after_the_atexit_handlers_and_the_flushed_output(tmp_path):
    marker = tmp_path / "atexit-ran"
    done = _run_command(
        "import atexit, sys\n"
        f"atexit.register(lambda: open({str(marker)!r}, 'w').write('yes'))\n"
        "from cellmap import cli\n"
        "print('printed before the end', end='')\n"  # buffered: lost unless flushed before leaving
        "sys.argv = ['cellmap', 'density', '--densities-per-mm2', '1024', '--json']\n"
        "cli.run()\n", tmp_path)
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith("printed before the end") and '"n_per_mm2": 1024' in done.stdout
    assert marker.read_text() == "yes"
    refused = _run_command("import sys\nfrom cellmap import cli\n"
                           "sys.argv = ['cellmap', 'density', '--densities-per-mm2', '1024', '--threshold', '2']\n"
                           "cli.run()\n", tmp_path)
    assert refused.returncode == cli.EXIT_ERROR and "threshold" in refused.stderr


def test_the_command_waits_for_a_thread_still_running(tmp_path):
    marker = tmp_path / "thread-done"
    done = _run_command(
        "import sys, threading, time\n"
        "from cellmap import cli\n"
        f"threading.Thread(target=lambda: (time.sleep(1.0), open({str(marker)!r}, 'w').write('yes'))).start()\n"
        "sys.argv = ['cellmap', 'density', '--densities-per-mm2', '1024', '--json']\n"
        "cli.run()\n", tmp_path)
    assert done.returncode == 0, done.stderr
    assert marker.read_text() == "yes"

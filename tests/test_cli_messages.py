"""What the ``dualguard`` command line tells its user: errors naming the option as typed,
``none`` where the help says so, output folders made on demand, and ``--help`` text."""

from __future__ import annotations

import ast
import inspect

import numpy as np
import pytest

from dualguard.track import load_track
from dualguard.track.mesh import surface_mesh
from tools import bench_brt, bench_planner, bench_sim, brt_tool, eval_tool, nav_tool, track_tool, view_tool
from tools.cli import main


def _error(capsys, argv: list[str]) -> str:
    """Runs ``dualguard argv``, expects exit code 2, returns the one error line."""
    assert main(argv) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1, lines
    return lines[0]


def _help(capsys, monkeypatch, argv: list[str]) -> str:
    monkeypatch.setenv("COLUMNS", "400")  # one line per option: no wrapping inside the phrases looked for
    with pytest.raises(SystemExit) as stop:
        main(argv + ["--help"])
    assert stop.value.code == 0
    return capsys.readouterr().out


def _xy_csv(path, widths: bool = False):
    phi = np.linspace(0, 2 * np.pi, 40, endpoint=False)
    rows = [f"{3 * np.cos(a)},{2 * np.sin(a)}" + (",0.5,0.5" if widths else "") for a in phi]
    path.write_text("\n".join(rows) + "\n")
    return path


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("DUALGUARD_CACHE", str(tmp_path / "cache"))
    return tmp_path / "cache"


# --- 1. `--spacing none`, as the help spells it -------------------------------------------------

@pytest.mark.parametrize("spelling", ["none", "None", "NONE"])
def test_import_spacing_none_keeps_the_csv_points(tmp_path, capsys, spelling):
    src = _xy_csv(tmp_path / "loop.csv", widths=True)
    out = tmp_path / "loop.json"
    assert main(["track", "import", str(src), "--out", str(out), "--spacing", spelling]) == 0
    assert load_track(out).num_points == 40  # not resampled


def test_import_help_says_how_to_keep_the_points(capsys, monkeypatch):
    shown = _help(capsys, monkeypatch, ["track", "import"])
    assert "--spacing FLOAT|none" in shown and "none keeps the CSV points" in shown


# --- 2. errors name the option as the user typed it ---------------------------------------------

@pytest.mark.parametrize("argv, message", [
    (["--episodes", "0"], "--episodes must be a positive integer, got 0"),
    (["--laps", "0"], "--laps must be a positive integer, got 0"),
    (["--samples", "0"], "--samples must be a positive integer, got 0"),
    (["--k-c", "-1"], "--k-c must be >= 0, got -1.0"),
    (["--time-limit", "0"], "--time-limit must be positive, got 0.0"),
    (["--seed", "-1"], "--seed must be an integer in [0, 2**32), got -1"),
    (["--obs-noise", "-1", "0", "0", "0"], "--obs-noise needs 4 finite values >= 0"),
    (["--friction", "0", "1"], "--friction must be > 0, got (0.0, 1.0)"),
    (["--mass", "2", "1"], "--mass must satisfy finite lo <= hi"),
    (["--lag", "-1", "0"], "--lag must be >= 0"),
    (["--controllers", "dual_guard"], "--controllers: unknown controller 'dual_guard'"),
    (["--resolution", "0"], "--resolution must be a positive number of metres, got 0.0"),
    (["--headings", "2"], "--headings must be an integer >= 4, got 2"),
])
def test_eval_errors_name_the_option(tmp_path, capsys, cache, argv, message):
    out = tmp_path / "ev"
    assert _error(capsys, ["eval", "--track", "oval", "--out", str(out)] + argv).startswith(f"dualguard: error: {message}")
    assert not out.exists() and not cache.exists()  # refused before any BRT or output


@pytest.mark.parametrize("argv, message", [
    (["--resolution", "0"], "--resolution must be a positive number of metres, got 0.0"),
    (["--resolution", "nan"], "--resolution must be a positive number of metres, got nan"),
    (["--headings", "3"], "--headings must be an integer >= 4, got 3"),
    (["--pad", "-1"], "--pad must be >= 0, got -1.0"),
])
def test_brt_errors_name_the_option(capsys, cache, argv, message):
    assert _error(capsys, ["brt", "oval"] + argv) == f"dualguard: error: {message}"
    assert not cache.exists()


def test_import_errors_name_the_options(tmp_path, capsys):
    src = _xy_csv(tmp_path / "file_xy.csv")
    out = tmp_path / "t.json"
    base = ["track", "import", str(src), "--out", str(out)]
    assert _error(capsys, base) == (f"dualguard: error: {src}: the file has no width columns; it needs "
                                    f"x,y,w_left,w_right columns, or pass --width (total track width in metres)")
    for option in ("--width", "--scale", "--spacing"):
        assert _error(capsys, base + [option, "0"]) == f"dualguard: error: {src}: {option} must be a positive number, got 0.0"
    assert _error(capsys, base + ["--width", "1", "--spacing", "1e-9"]).endswith("use a larger --spacing")
    assert "--clockwise applies to mesh files only" in _error(capsys, base + ["--width", "1", "--clockwise"])
    assert _error(capsys, base + ["--width", "1", "--name", "a b"]).startswith("dualguard: error: --name: the track name")
    mesh = tmp_path / "oval.stl"
    surface_mesh(load_track("oval")).export(mesh)
    assert _error(capsys, ["track", "import", str(mesh), "--out", str(out), "--width", "2", "--format", "tum"]) == (
        f"dualguard: error: {mesh}: --width and --format apply to CSV files only")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file_xy.csv", "oval.stl"]


@pytest.mark.parametrize("argv, message", [
    (["--width-min", "2", "--width-max", "1"], "--width-min 2 is more than --width-max 1"),
    (["--length-min", "40"], "--length-min 40 is more than --length-max 30"),
    (["--width-min", "0"], "--width-min must be a positive number, got 0.0"),
    (["--size-y", "nan"], "--size-y must be a positive number, got nan"),
    (["--size-x", "1"], "--size-x and --size-y must exceed --width-max 1.3, got 1 x 6"),
    (["--seed", "-1"], "--seed must be >= 0, got -1"),
    (["--name", "a/b"], "--name: the track name must be letters"),
])
def test_new_errors_name_the_options(tmp_path, capsys, argv, message):
    argv = ["--seed", "1"] + argv if "--seed" not in argv else argv
    line = _error(capsys, ["track", "new", "--out", str(tmp_path / "new" / "t.json")] + argv)
    assert line.startswith(f"dualguard: error: {message}")
    assert list(tmp_path.iterdir()) == []


def test_new_that_finds_no_track_names_the_options(tmp_path, capsys):
    line = _error(capsys, ["track", "new", "--seed", "1", "--size-x", "3", "--size-y", "3",
                           "--out", str(tmp_path / "t.json")])
    assert "no valid track in 200 attempts" in line
    assert line.endswith("Widen --size-x/--size-y or --length-min/--length-max, or narrow --width-min/--width-max")


# --- 3. missing output folders are made (and only on success) -----------------------------------

def test_track_commands_make_missing_output_folders(tmp_path, capsys):
    new = tmp_path / "a" / "b" / "new.json"
    assert main(["track", "new", "--seed", "5", "--out", str(new)]) == 0
    assert load_track(new).name == "gen_5"
    assert "file exists; pass --force" in _error(capsys, ["track", "new", "--seed", "6", "--out", str(new)])
    assert main(["track", "new", "--seed", "6", "--out", str(new), "--force"]) == 0

    src = _xy_csv(tmp_path / "loop.csv", widths=True)
    imported = tmp_path / "c" / "d" / "loop.csv"
    assert main(["track", "import", str(src), "--out", str(imported)]) == 0
    assert load_track(imported).name == "loop"
    assert "file exists; pass --force" in _error(capsys, ["track", "import", str(src), "--out", str(imported)])

    meshes = tmp_path / "e" / "f"
    assert main(["track", "export", "oval", "--out-dir", str(meshes)]) == 0
    assert sorted(p.name for p in meshes.iterdir()) == ["oval_surface.stl", "oval_wall_left.stl",
                                                         "oval_wall_right.stl"]
    assert "file exists; pass --force" in _error(capsys, ["track", "export", "oval", "--out-dir", str(meshes)])
    assert not list(tmp_path.rglob("*.tmp"))


def test_failed_track_commands_make_no_folder(tmp_path, capsys):
    _error(capsys, ["track", "import", str(_xy_csv(tmp_path / "xy.csv")), "--out", str(tmp_path / "g" / "t.json")])
    _error(capsys, ["track", "new", "--seed", "1", "--out", str(tmp_path / "h" / "t.txt")])
    _error(capsys, ["track", "export", "no_such_track", "--out-dir", str(tmp_path / "i")])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["xy.csv"]


# --- 4. --help -----------------------------------------------------------------------------------

@pytest.mark.parametrize("argv, usage", [
    (["brt"], "[NAME]"), (["track", "show"], "[NAME]"), (["track", "export"], "[NAME]"), (["track", "import"], "FILE"),
])
def test_positional_arguments_are_named_as_in_the_readme(capsys, monkeypatch, argv, usage):
    shown = _help(capsys, monkeypatch, argv)
    usage_line = shown.splitlines()[0] + " "
    assert usage_line.startswith("usage: dualguard ") and f" {usage} " in usage_line, usage_line
    assert any(line.strip("│| ").startswith(f"{usage} ") for line in shown.splitlines())  # the arguments box
    assert "[STR]" not in shown and " PATH " not in usage_line


@pytest.mark.parametrize("argv", [["track", "new"], ["track", "import"], ["bench", "planner"], ["bench", "sim"]])
def test_nested_commands_have_no_cmd_group(capsys, monkeypatch, argv):
    shown = _help(capsys, monkeypatch, argv)
    assert "cmd options" not in shown
    description = shown.split("\n\n")[1].splitlines()[0]
    assert shown.count(description) == 1  # said once, not again at the top of an options box


def test_help_phrases_are_not_broken_across_lines(capsys, monkeypatch):
    shown = _help(capsys, monkeypatch, ["eval"])
    assert ("Rollout backend: auto (Pallas on a GPU, scan on a CPU), scan, pallas (GPU only) or pallas_interpret "
            "(the Pallas kernel interpreted") in shown
    assert ("Value file to write; an existing one of other settings is replaced only with --rebuild. (default: the "
            "cache, ~/.cache/dualguard or $DUALGUARD_CACHE)") in (
        _help(capsys, monkeypatch, ["brt"]))
    assert "at several headings as one picture; the BRT is built" in _help(capsys, monkeypatch, ["track", "show"])


@pytest.mark.parametrize("cls", [eval_tool.EvalCommand, brt_tool.BrtCommand, track_tool.TrackNew,
                                 track_tool.TrackImport, track_tool.TrackShow, track_tool.TrackExport,
                                 bench_planner.PlannerBench, bench_brt.BrtBench, bench_sim.SimBench,
                                 nav_tool.NavCommand, view_tool.ViewCommand])
def test_docstrings_render_as_whole_sentences(cls):
    """tyro keeps a field docstring's line breaks, and a class docstring's before a line that
    does not start with a letter: field docstrings are one line, class docstring lines start
    with a letter."""
    tree = ast.parse(inspect.getsource(cls))
    body = tree.body[0].body
    for line in inspect.cleandoc(ast.get_docstring(tree.body[0], clean=False)).splitlines()[1:]:
        assert line[:1].isalpha(), f"{cls.__name__}: {line!r}"
    for node, after in zip(body, body[1:]):
        if isinstance(node, ast.AnnAssign) and isinstance(after, ast.Expr) and isinstance(after.value, ast.Constant):
            assert "\n" not in after.value.value, f"{cls.__name__}.{node.target.id}"


def test_eval_options_that_pass_through_keep_their_values():
    cfg = eval_tool.EvalCommand(track="oval", episodes=2, k_c=0.25, time_limit=9.0, friction=(0.8, 1.2)).config()
    assert (cfg.episodes, cfg.k_c, cfg.time_limit, cfg.randomization.friction_scale) == (2, 0.25, 9.0, (0.8, 1.2))


@pytest.mark.parametrize("argv", [["eval"], ["brt"], ["nav"], ["view"], ["track", "new"], ["track", "import"],
                                  ["track", "show"], ["track", "export"], ["bench", "planner"], ["bench", "brt"],
                                  ["bench", "sim"]])
def test_every_default_is_shown(capsys, monkeypatch, argv):
    """Every option's help says its default once, and not empty: one worked out at run time
    says what it is, not '(default: )' or the placeholder beside its own text ('(default:
    64 on a CPU, ...). (default: 0)')."""
    import re

    shown = _help(capsys, monkeypatch, argv)
    options, current = {}, None
    for line in shown.replace("│", " ").splitlines():  # boxed on a terminal, plain here
        start = re.match(r" {2}(-h|--[\w-]+|[A-Z][A-Z_]*)\b", line)
        if start:
            current = start.group(1)
            options[current] = ""
        elif not line.startswith("   ") or not line.strip():
            current = None
        if current:
            options[current] += " " + line.strip()
    options.pop("-h", None)
    assert options, shown
    for name, text in options.items():
        marks = re.findall(r"\(default: ([^)]*)\)|(\(required\))", text)
        assert len(marks) == 1 and any(marks[0]), f"{argv} {name}: {text}"


@pytest.mark.parametrize("argv, command", [
    (["eval", "--bogus"], "dualguard eval"),
    (["bench", "planner", "--sample", "8"], "dualguard bench planner"),
    (["track", "bogus"], "dualguard track"),
    (["bogus"], "dualguard"),
])
def test_parse_errors_point_to_the_command_help(capsys, monkeypatch, argv, command):
    """tyro's parse errors end with the ``--help`` of the command that was typed, not the
    root's: a wrong option of ``eval`` sends its user to ``dualguard eval --help``."""
    monkeypatch.setenv("COLUMNS", "400")
    with pytest.raises(SystemExit) as stop:
        main(argv)
    assert stop.value.code == 2
    captured = capsys.readouterr()
    footer = captured.out + captured.err
    assert f"For full helptext, run {command} --help" in footer, footer

"""The command line's own parts: shipped recipes by name, option dataclasses bound to commands
(one flag per field, help from the field's comment), and the option precedence
defaults < --options FILE < --set < flags."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Annotated

import pytest
import typer
from helpers import ROOT, cli
from typer.testing import CliRunner

from surgical3d.cli import bind_options
from surgical3d.errors import OptionError
from surgical3d.recipe import field_docs, load_config, resolve_recipe, shipped_recipes


@dataclass(frozen=True)
class Toy:
    """A small option set with every kind of field the binder handles."""

    name: str  # what to call it
    count: int = 2  # how many
    ratio: float = 0.5
    flag: bool = False  # switch it on
    tags: tuple[str, ...] = ("a",)  # repeatable
    limit: int | None = None  # none by default
    size: tuple[int, int] = (4, 3)  # WxH
    extra: dict[str, float] = field(default_factory=dict)  # only through --set


def _toy_app(seen: list[Toy]) -> typer.Typer:
    app = typer.Typer()

    @app.command()
    @bind_options(Toy, flags={"tags": ("--tag",)}, parsers={"size": lambda v: tuple(int(x) for x in v.split("x"))})
    def run(
        options: str | None = None,
        set_: Annotated[list[str] | None, typer.Option("--set")] = None,
        values: dict | None = None,
    ) -> None:
        seen.append(load_config(Toy, options, set_, values))

    return app


def test_every_field_is_a_flag_with_its_comment_as_help():
    out = CliRunner().invoke(_toy_app([]), ["--help"], terminal_width=200).output
    for flag in ("--name", "--count", "--ratio", "--flag", "--no-flag", "--tag", "--limit", "--size"):
        assert flag in out
    assert "--extra" not in out  # a table: --set extra.k=v reaches it
    assert "what to call it" in out and "switch it on" in out
    assert field_docs(Toy) == {
        "name": "what to call it",
        "count": "how many",
        "flag": "switch it on",
        "tags": "repeatable",
        "limit": "none by default",
        "size": "WxH",
        "extra": "only through --set",
    }


def test_flags_beat_set_which_beats_the_file_which_beats_the_defaults(tmp_path):
    seen: list[Toy] = []
    app = _toy_app(seen)
    f = tmp_path / "o.toml"
    f.write_text('name = "file"\ncount = 7\nratio = 0.25\ntags = ["x", "y"]\n[extra]\nk = 1.5\n')
    res = CliRunner().invoke(
        app,
        ["--options", str(f), "--set", "count=9", "--set", "ratio=0.125", "--ratio", "0.75", "--flag", "--tag", "z"],
    )
    assert res.exit_code == 0, res.output
    assert seen[-1] == Toy("file", 9, 0.75, True, ("z",), None, (4, 3), {"k": 1.5})
    res = CliRunner().invoke(app, ["--name", "n", "--size", "8x6", "--limit", "3"])
    assert res.exit_code == 0, res.output
    assert seen[-1] == Toy("n", limit=3, size=(8, 6))


def test_option_errors_name_the_file_and_key(tmp_path):
    f = tmp_path / "o.toml"
    f.write_text('name = "x"\ncount = "many"\n')
    with pytest.raises(OptionError) as e:
        load_config(Toy, f)
    assert str(e.value) == f"{f}: count = 'many': expected an integer"
    with pytest.raises(OptionError) as e:
        load_config(Toy, None, ["name=x", "cuont=3"])
    assert str(e.value).startswith("cuont = 3: unknown key (known: ['count', 'extra', 'flag', ")
    with pytest.raises(OptionError) as e:
        load_config(Toy, None, [])
    assert str(e.value) == "name = None: is required"


def test_shipped_recipes_resolve_by_name_and_paths_win(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert resolve_recipe("quickstart") == shipped_recipes()["quickstart"]
    assert resolve_recipe("quickstart.toml") == shipped_recipes()["quickstart"]
    (tmp_path / "quickstart.toml").write_text("")
    assert resolve_recipe("quickstart.toml").resolve() == tmp_path / "quickstart.toml"  # a file here wins
    res = cli("render", "--recipe", "quikstart", "--out", str(tmp_path / "o"), cwd=tmp_path)
    assert res.returncode == 2
    known = sorted(shipped_recipes())
    assert res.stderr.strip() == (
        f"error: quikstart: <file> = 'quikstart': cannot read recipe: No such file or directory (shipped recipes: {known})"
    )
    listed = cli("recipes", cwd=tmp_path).stdout.split("\n")
    assert [line.split()[0] for line in listed if line] == known


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--shard", "x"], "--shard = 'x': expected I/N (e.g. 0/4)"),
        (["--shard", "5/3"], "--shard = '5/3': must be I/N with 0 <= I < N"),
        (["--workers", "0"], "--workers = 0: must be >= 1"),
        (["--executor", "dask"], "--executor = 'dask': unknown executor (known: ['local', 'ray'])"),
    ],
)
def test_bad_render_flags_are_option_errors(tmp_path, args, message):
    res = cli("render", "--recipe", "quickstart", "--out", str(tmp_path / "o"), *args, cwd=tmp_path)
    assert (res.returncode, res.stderr.strip()) == (2, f"error: {message}")
    assert not (tmp_path / "o").exists()  # refused before anything is written


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (
            ["import", "IN", "--format", "kitti", "--out", "o"],
            "--format = 'kitti': must be one of ['middlebury', 'scared', 'servct', 'generic']",
        ),
        (["evaluate", "IN", "--out", "o"], "--checkpoint = None: give exactly one of --checkpoint or --preset"),
        (["preview", "IN", "--n", "0"], "--n = 0: must be >= 1"),
    ],
)
def test_bad_flags_of_import_evaluate_and_preview_are_one_line(tmp_path, args, message):
    res = cli(*[str(tmp_path) if a == "IN" else a for a in args], cwd=tmp_path)
    assert (res.returncode, res.stderr.strip()) == (2, f"error: {message}")
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # nothing written


def test_the_command_line_starts_without_importing_torch_or_usd():
    """Every command pays the CLI's import: torch (over a second) and usd-core load only in the
    commands that use them."""
    import subprocess
    import sys

    code = "import sys, surgical3d.cli; print(sorted(m for m in ('torch', 'pxr') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_python_dash_m_surgical3d_is_the_command_line():
    import subprocess
    import sys

    res = subprocess.run([sys.executable, "-m", "surgical3d", "recipes"], capture_output=True, text=True, cwd=ROOT)
    assert res.returncode == 0 and "quickstart" in res.stdout, res.stderr


def test_policy_commands_are_thin_and_speak_one_line_errors(tmp_path):
    """``eval-policy expert`` prints ``success k/N`` first; bad flags of ``train-policy`` and
    ``eval-policy`` are one line and exit 2."""
    res = cli("eval-policy", "expert", "--recipe", "demo_peg_pickup", "--episodes", "2", "--no-render", "-q")
    assert res.returncode == 0, res.stderr
    assert res.stdout.splitlines()[0] == "success 2/2"
    res = cli("train-policy", "--data", str(tmp_path), "--out", str(tmp_path / "run"), "--policy", "diffusion")
    assert res.returncode == 2
    assert res.stderr.strip() == "error: --policy = 'diffusion': unknown policy (known: sst, act)"
    res = cli("eval-policy", "expert", "--recipe", "demo_peg_pickup", "--episodes", "3:1", "--no-render")
    assert res.returncode == 2
    assert res.stderr.strip() == "error: --episodes = '3:1': needs B > A"
    res = cli("eval-policy", "expert", "--recipe", "demo_peg_pickup", "--kinematic-offset", "5cm", "--no-render")
    assert res.returncode == 2
    assert res.stderr.strip() == "error: --kinematic-offset = '5cm': expected e.g. 5mm,5deg"

"""The ``surgical3d`` command line: parses, loads the recipe, calls the stage function.

Errors a user can cause (:class:`Surgical3DError`) print one line and exit with status 2;
``--debug`` shows the traceback instead. Progress bars live here, not in the library.
"""

from __future__ import annotations

import dataclasses
import inspect
import logging
import sys
import traceback
import types
import typing
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Any

import typer

from .errors import DatasetError, OptionError, Surgical3DError
from .recipe import field_docs, load_config, shipped_recipes

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    help="Synthetic and pseudo-labelled stereo endoscopy data with exact 3D geometry.",
)
_STATE = {"debug": False, "quiet": False}


RECIPE_HELP = "Recipe TOML file, or the name of a shipped recipe (see `surgical3d recipes`)."
Debug = Annotated[bool, typer.Option("--debug", help="Show tracebacks and debug logs.")]
Quiet = Annotated[bool, typer.Option("--quiet", "-q", help="No progress bars or info logs.")]


def _set_flags(debug: bool, quiet: bool) -> None:
    _STATE["debug"] = _STATE["debug"] or debug
    _STATE["quiet"] = _STATE["quiet"] or quiet
    # Progress bars and summary lines are the CLI's own output; library INFO logs would break the
    # one-line error rule, so only warnings show unless --debug.
    level = logging.DEBUG if _STATE["debug"] else (logging.ERROR if _STATE["quiet"] else logging.WARNING)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr, force=True)
    # PyOpenGL's notice about its optional accelerator module is noise for users.
    logging.getLogger("OpenGL").setLevel(logging.WARNING)


# --------------------------------------------------------------------------------------------
# Option dataclasses bound to commands: one option per field, from the dataclass itself.


def _cli_type(tp: Any) -> Any:
    """The Typer type of a dataclass field's type, or None for fields only --set reaches."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        members = [a for a in typing.get_args(tp) if a is not type(None)]
        return _cli_type(members[0]) if len(members) == 1 else None
    if tp in (str, int, float, bool):
        return tp
    if origin is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return list[args[0]]  # type: ignore[valid-type]
        return tp
    if origin is list:
        return tp
    return None


def bind_options(
    cls: type,
    *,
    flags: dict[str, tuple[str, ...]] | None = None,
    parsers: dict[str, Callable[[str], Any]] | None = None,
    skip: tuple[str, ...] = (),
) -> Callable[[Callable[..., None]], Callable[..., None]]:
    """Give a command one ``--field-name`` option per field of the dataclass ``cls`` (help: the
    field's comment; default: unset). The command receives the flags given as ``values``
    (field → value) and builds ``cls`` with :func:`surgical3d.recipe.load_config`, so the
    precedence is: defaults < ``--options FILE`` < ``--set key=value`` < explicit flags."""
    flags, parsers = flags or {}, parsers or {}
    docs = field_docs(cls)
    hints = typing.get_type_hints(cls)
    bound: list[tuple[str, str]] = []  # (field, parameter name)
    params: list[inspect.Parameter] = []
    for f in dataclasses.fields(cls):
        tp = str if f.name in parsers else _cli_type(hints[f.name])
        if f.name in skip or tp is None:
            continue
        decls = flags.get(f.name, (f"--{f.name.replace('_', '-')}",))
        if tp is bool:
            decls = (f"{decls[0]}/--no-{decls[0][2:]}", *decls[1:])
        default = f.default if f.default is not dataclasses.MISSING else None
        if f.default_factory is not dataclasses.MISSING:
            default = f.default_factory()
        help_ = docs.get(f.name, "")
        if default is not None:
            help_ = f"{help_} [default: {default}]".strip()
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            help_ = f"{help_} [required]".strip()
        pname = f"opt_{f.name}"
        ann = Annotated[tp | None, typer.Option(*decls, help=help_, show_default=False)]  # type: ignore[valid-type]
        params.append(inspect.Parameter(pname, inspect.Parameter.KEYWORD_ONLY, default=None, annotation=ann))
        bound.append((f.name, pname))

    def decorate(fn: Callable[..., None]) -> Callable[..., None]:
        own_hints = typing.get_type_hints(fn, include_extras=True)
        own = [
            p.replace(kind=inspect.Parameter.KEYWORD_ONLY, annotation=own_hints.get(p.name, p.annotation))
            for p in inspect.signature(fn).parameters.values()
            if p.name != "values"
        ]

        def command(**kwargs: Any) -> None:
            values = {}
            with _user_errors():  # a parser's OptionError is one line, like the command's own
                for field_name, pname in bound:
                    v = kwargs.pop(pname, None)
                    if v is not None:
                        values[field_name] = parsers[field_name](v) if field_name in parsers else v
            fn(**kwargs, values=values)

        sig = inspect.Signature([*own, *params])
        command.__signature__ = sig  # type: ignore[attr-defined]
        command.__annotations__ = {p.name: p.annotation for p in sig.parameters.values()}
        command.__name__, command.__doc__, command.__module__ = fn.__name__, fn.__doc__, fn.__module__
        return command

    return decorate


OptionsFile = Annotated[
    Path | None, typer.Option("--options", help="TOML file of options (keys as the flags, with _).")
]
SetOptions = Annotated[
    list[str] | None, typer.Option("--set", help="Option override key=value, TOML value (repeatable).")
]


@app.callback()
def _main(debug: Debug = False, quiet: Quiet = False) -> None:
    _STATE.update(debug=False, quiet=False)
    _set_flags(debug, quiet)


@contextmanager
def _user_errors() -> Iterator[None]:
    """A user's error (:class:`Surgical3DError`) becomes one line ``error: ...`` and exit status
    2; with ``--debug`` its traceback comes first. Any other exception is a bug: it propagates."""
    try:
        yield
    except Surgical3DError as err:
        if _STATE["debug"]:
            traceback.print_exc(file=sys.stderr)
        typer.echo(f"error: {err}", err=True)
        raise typer.Exit(2) from None


class _Progress:
    """A tqdm bar created on the first report, once the library knows the total."""

    def __init__(self, desc: str, unit: str = "pair"):
        self.desc, self.unit = desc, unit
        self.bar: Any = None

    def __call__(self, n: int, total: int) -> None:
        if self.bar is None:
            from tqdm import tqdm

            self.bar = tqdm(total=total, desc=self.desc, unit=self.unit, disable=_STATE["quiet"], file=sys.stderr)
        self.bar.update(n)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _parse_shard(value: str | None) -> tuple[int, int] | None:
    if value is None:
        return None
    try:
        i, n = (int(x) for x in value.split("/"))
    except ValueError:
        raise OptionError("--shard", value, "expected I/N (e.g. 0/4)") from None
    return i, n


@app.command()
def render(
    recipe: Annotated[Path, typer.Option("--recipe", "-r", help=RECIPE_HELP)],
    out: Annotated[Path, typer.Option("--out", "-o", help="Dataset directory.")],
    num_samples: Annotated[int | None, typer.Option(help="Override render.num_samples.")] = None,
    workers: Annotated[int, typer.Option(help="Rendering processes.")] = 1,
    shard: Annotated[str | None, typer.Option(help="Render only shard I of N (I/N), for array jobs.")] = None,
    set_: Annotated[list[str] | None, typer.Option("--set", help="Recipe override key=value (repeatable).")] = None,
    keep_usd: Annotated[bool, typer.Option(help="Keep each sample's USD stage under DIR/usd.")] = False,
    overwrite: Annotated[bool, typer.Option(help="Delete this directory's dataset first.")] = False,
    executor: Annotated[str, typer.Option(help="local (processes) or ray (one task per shard).")] = "local",
    address: Annotated[str | None, typer.Option(help="Ray cluster: auto or HOST:PORT (default: start one).")] = None,
    debug: Debug = False,
    quiet: Quiet = False,
) -> None:
    """Render a synthetic dataset (resumes an interrupted run)."""
    _set_flags(debug, quiet)
    from .synth import load_recipe, render_dataset

    with _user_errors():
        overrides = list(set_ or [])
        if num_samples is not None:
            overrides.append(f"render.num_samples={num_samples}")
        rec = load_recipe(recipe, overrides)
        sh = _parse_shard(shard)
        bar = _Progress("render")
        try:
            res = render_dataset(
                rec,
                out,
                workers=workers,
                shard=sh,
                overwrite=overwrite,
                keep_usd=keep_usd,
                executor=executor,
                address=address,
                progress=bar,
            )
        finally:
            bar.close()
        done = "dataset complete" if res["finalized"] else "other shards still missing"
        typer.echo(f"{out}: {res['rendered']} shards rendered, {res['skipped']} already there; {done}", err=True)


def _pseudolabel_options() -> type:
    from .pseudolabel import PseudolabelOptions

    return PseudolabelOptions


@app.command()
@bind_options(_pseudolabel_options(), flags={"masks": ("--mask",)})
def pseudolabel(
    inputs: Annotated[list[Path], typer.Argument(help="Folders or videos of real stereo recordings.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Dataset directory.")],
    options: OptionsFile = None,
    set_: SetOptions = None,
    on_bad_files: Annotated[
        str, typer.Option(help="error: stop at a bad recording; warn: log, count, go on; skip: count, go on.")
    ] = "error",
    overwrite: Annotated[bool, typer.Option(help="Delete this directory's pseudo-labels first.")] = False,
    debug: Debug = False,
    quiet: Quiet = False,
    values: dict[str, Any] | None = None,
) -> None:
    """Pseudo-label real stereo videos into confidence-filtered shards (resumes per recording).

    Every option of PseudolabelOptions is a flag (``--mask none`` keeps every pixel); the
    labeler's own options go through ``--set labeler_options.NAME=VALUE``."""
    _set_flags(debug, quiet)
    from .pseudolabel import PseudolabelOptions, pseudolabel_dataset

    with _user_errors():
        opts = load_config(PseudolabelOptions, options, list(set_ or []), values)
        bar = _Progress("pseudolabel")
        try:
            res = pseudolabel_dataset(
                list(inputs) if len(inputs) > 1 else inputs[0],
                out,
                options=opts,
                on_bad_files=on_bad_files,
                overwrite=overwrite,
                progress=bar,
            )
        finally:
            bar.close()
        skipped = f", {res['skipped']} bad recordings skipped" if res["skipped"] else ""
        typer.echo(
            f"{out}: {res['labelled']} recordings labelled, {res['resumed']} already there{skipped}; "
            f"{res['rows']} pairs in the dataset",
            err=True,
        )


def _parse_resolution(value: str) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in value.lower().split("x"))
    except ValueError:
        raise OptionError("--resolution", value, "expected WxH, e.g. 512x384") from None
    return w, h


def _finetune_options() -> type:
    from .train import FinetuneConfig

    return FinetuneConfig


@app.command()
@bind_options(
    _finetune_options(),
    flags={"out": ("--out", "-o"), "weights": ("--weight",), "num_workers": ("--workers",)},
    parsers={"resolution": _parse_resolution, "eval_resolution": _parse_resolution},
    skip=("extra",),
)
def finetune(
    config: Annotated[
        str | None,
        typer.Option(
            "--config",
            "--options",
            help="TOML file of options (keys: the FinetuneConfig field names), or a shipped one by name "
            "(surgical3d/recipes/finetune/, e.g. vggt_heads_cpu). Flags and --set override it.",
        ),
    ] = None,
    set_: SetOptions = None,
    debug: Debug = False,
    quiet: Quiet = False,
    values: dict[str, Any] | None = None,
) -> None:
    """Finetune the geometry transformer (ConfLoss(Regr3D)) or VGGT (``--preset vggt-*``: depth,
    point and camera losses; ``--freeze aggregator`` trains its heads) on surgical3d shards (resumes).

    Every field of FinetuneConfig is a flag (``--data`` and ``--weight`` repeat; ``--resolution
    WxH``), or a key of the ``--config`` TOML file."""
    _set_flags(debug, quiet)
    from .train import finetune as run_finetune
    from .train.config import load_finetune_config

    with _user_errors():
        cfg = load_finetune_config(config, list(set_ or []), values)
        res = run_finetune(cfg, show_progress=not _STATE["quiet"])
    after = res.get("after")
    held = ", ".join(f"{k} {v:.4g}" for k, v in after.items()) if after else "none (no val or test shards)"
    typer.echo(f"{cfg.out}: {cfg.steps} steps; held-out {held}", err=True)


@app.command()
def evaluate(
    data: Annotated[list[Path], typer.Argument(help="Datasets with depth (synthetic, pseudo, real).")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Folder for rows.csv, summary.json and the PNGs.")],
    checkpoint: Annotated[Path | None, typer.Option(help="Model checkpoint (official MASt3R/DUSt3R or ours).")] = None,
    preset: Annotated[str | None, typer.Option(help="A randomly initialised preset instead (e.g. tiny).")] = None,
    split: Annotated[str | None, typer.Option(help="Split to evaluate (default: all shards).")] = None,
    resolution: Annotated[str, typer.Option(help="512 (aspect buckets) or WxH.")] = "512",
    depth_cap_m: Annotated[
        float | None, typer.Option(help="Leave out ground truth beyond it; clip predictions.")
    ] = None,
    max_rows: Annotated[int | None, typer.Option(help="Evaluate the first N rows only.")] = None,
    device: Annotated[str, typer.Option(help="torch device.")] = "cpu",
    debug: Debug = False,
    quiet: Quiet = False,
) -> None:
    """Depth and point-map metrics of a model, beside the constant-median predictor and bare SGBM."""
    _set_flags(debug, quiet)
    from .evaluate import evaluate_dataset

    with _user_errors():
        if (checkpoint is None) == (preset is None):
            raise OptionError("--checkpoint", checkpoint, "give exactly one of --checkpoint or --preset")
        model: Any = checkpoint
        if preset is not None:
            from .model import build

            model = build(preset)
        res: int | tuple[int, int] = int(resolution) if resolution.isdigit() else _parse_resolution(resolution)
        bar = _Progress("evaluate")
        try:
            summary = evaluate_dataset(
                model,
                list(data) if len(data) > 1 else data[0],
                out_dir=out,
                split=split,
                resolution=res,
                depth_cap_m=depth_cap_m,
                max_rows=max_rows,
                device=device,
                progress=bar,
            )
        finally:
            bar.close()
        m = summary["metrics"]
        line = (
            f"{out}: {summary['rows']} rows; AbsRel (median scaled) model {m['all/model/scaled/abs_rel']:.4f}, "
            f"constant {m['all/constant_median/scaled/abs_rel']:.4f}"
        )
        if summary["sgbm_rows"]:
            line += (
                f"; on SGBM's pixels SGBM {m['sgbm/sgbm/metric/abs_rel']:.4f} (metric), "
                f"model {m['sgbm/model/scaled/abs_rel']:.4f}"
            )
        typer.echo(line, err=True)


@app.command()
def view(
    data: Annotated[Path, typer.Argument(help="A dataset (synthetic, pseudo or real rows).")],
    out: Annotated[Path | None, typer.Option("--out", "-o", help="The .rrd file (default: DIR/view.rrd).")] = None,
    rows: Annotated[str | None, typer.Option(help="Rows to log, e.g. 0,3,5-9 (default: the first 8).")] = None,
    split: Annotated[str | None, typer.Option(help="Split to read (default: all shards).")] = None,
    max_points: Annotated[int, typer.Option(help="At most this many points per point cloud.")] = 100_000,
    checkpoint: Annotated[
        Path | None, typer.Option(help="Also log this model's prediction (official MASt3R/DUSt3R or ours).")
    ] = None,
    resolution: Annotated[str, typer.Option(help="The prediction's size: 512 (aspect buckets) or WxH.")] = "512",
    pred_mode: Annotated[
        str, typer.Option(help="scaled (median scaled, as evaluate) or metric (as predicted).")
    ] = "scaled",
    device: Annotated[str, typer.Option(help="torch device.")] = "cpu",
    debug: Debug = False,
    quiet: Quiet = False,
) -> None:
    """Write a Rerun recording of a dataset (cameras, images, depth, point clouds, a prediction).

    Open it with ``rerun DIR/view.rrd``. Needs the view extra of the package (rerun-sdk)."""
    _set_flags(debug, quiet)
    from .view import parse_rows, view_dataset

    with _user_errors():
        chosen = parse_rows(rows) if rows is not None else None
        res: int | tuple[int, int] = int(resolution) if resolution.isdigit() else _parse_resolution(resolution)
        bar = _Progress("view", unit="row")
        try:
            result = view_dataset(
                data,
                out,
                rows=chosen,
                split=split,
                max_points=max_points,
                model=checkpoint,
                resolution=res,
                pred_mode=pred_mode,
                device=device,
                progress=bar,
            )
        finally:
            bar.close()
        pred = f", {result.predicted_points} predicted" if result.checkpoint else ""
        typer.echo(
            f"{result.path}: {len(result.rows)} rows, {result.points} points{pred}; open it with `rerun {result.path}`",
            err=True,
        )


@app.command("import")
def import_(
    inputs: Annotated[list[Path], typer.Argument(help="Folders of real recordings with ground-truth depth.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Dataset directory.")],
    format: Annotated[str, typer.Option(help="middlebury | scared | servct | generic.")],
    split: Annotated[str, typer.Option(help="Split of every row.")] = "test",
    depth_units: Annotated[str, typer.Option(help="generic: m | cm | mm | um, or metres per unit.")] = "m",
    calibration: Annotated[Path | None, typer.Option(help="One calibration file for every recording.")] = None,
    calibration_units: Annotated[str, typer.Option(help="auto | mm | m (for T).")] = "auto",
    depth_scale: Annotated[float | None, typer.Option(help="Metres per depth step (default: chosen).")] = None,
    rows_per_shard: Annotated[int, typer.Option(help="Rows per shard.")] = 16,
    overwrite: Annotated[bool, typer.Option(help="Delete this directory's dataset first.")] = False,
    debug: Debug = False,
    quiet: Quiet = False,
) -> None:
    """Import real stereo recordings with measured depth as a dataset (source = real)."""
    _set_flags(debug, quiet)
    from .groundtruth import import_groundtruth

    with _user_errors():
        units: str | float = depth_units
        try:
            units = float(depth_units)
        except ValueError:
            pass
        bar = _Progress("import")
        try:
            man = import_groundtruth(
                list(inputs),
                out,
                format=format,
                split=split,
                depth_units=units,
                calibration=calibration,
                calibration_units=calibration_units,
                depth_scale=depth_scale,
                rows_per_shard=rows_per_shard,
                overwrite=overwrite,
                progress=bar,
            )
        finally:
            bar.close()
        typer.echo(f"{out}: {man['num_rows']} real pairs ({format}), depth step {man['depth_scale']:g} m", err=True)


@app.command()
def finalize(
    root: Annotated[Path, typer.Argument(help="Dataset directory.")],
    debug: Debug = False,
    quiet: Quiet = False,
) -> None:
    """Write the manifest, card and preview once all shards exist (array jobs do it themselves)."""
    _set_flags(debug, quiet)
    from .synth import finalize_dir

    with _user_errors():
        manifest = finalize_dir(root)
    typer.echo(f"{root}: {manifest['num_rows']} pairs in {len(manifest['shards'])} shards")


@app.command()
def compose(
    recipe: Annotated[Path, typer.Option("--recipe", "-r", help=RECIPE_HELP)],
    index: Annotated[int, typer.Option("--index", "-i", help="Sample index.")] = 0,
    output: Annotated[Path, typer.Option("-o", "--output", help="Stage file (.usda).")] = Path("scene.usda"),
    set_: Annotated[list[str] | None, typer.Option("--set", help="Recipe override key=value.")] = None,
    debug: Debug = False,
    quiet: Quiet = False,
) -> None:
    """Write one sample's USD stage (open it in usdview / Omniverse)."""
    _set_flags(debug, quiet)
    from .synth import compose_to_file, load_recipe

    with _user_errors():
        rec = load_recipe(recipe, list(set_ or []))
        path = compose_to_file(rec, index, output)
        typer.echo(str(path))


@app.command()
def demos(
    recipe: Annotated[Path, typer.Option("--recipe", "-r", help=RECIPE_HELP + " It needs a [demo] section.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Dataset directory (LeRobot v3.0 layout).")],
    episodes: Annotated[int | None, typer.Option(help="Episodes to record (default: demo.episodes).")] = None,
    workers: Annotated[int, typer.Option(help="Rendering processes.")] = 1,
    set_: Annotated[list[str] | None, typer.Option("--set", help="Recipe override key=value (repeatable).")] = None,
    overwrite: Annotated[bool, typer.Option(help="Delete this directory's dataset first.")] = False,
    also_shards: Annotated[
        bool, typer.Option(help="Also write every frame (exact depth, poses) as schema-v1 shards under DIR/shards.")
    ] = False,
    debug: Debug = False,
    quiet: Quiet = False,
) -> None:
    """Record scripted expert demonstrations as a LeRobot v3.0 dataset (resumes per episode)."""
    _set_flags(debug, quiet)
    from .demos import generate_demos
    from .synth import load_recipe

    with _user_errors():
        rec = load_recipe(recipe, list(set_ or []))
        bar = _Progress("demos", unit="episode")
        total = episodes if episodes is not None else (rec.demo.episodes if rec.demo else 0)

        def on_episode(_rec: dict[str, Any]) -> None:
            bar(1, total)

        try:
            m = generate_demos(
                rec,
                out,
                episodes=episodes,
                workers=workers,
                overwrite=overwrite,
                on_episode=on_episode,
                also_shards=also_shards,
            )
        finally:
            bar.close()
    typer.echo(
        f"{out}: {m['total_episodes']} episodes, {m['total_frames']} frames; expert success "
        f"{m['successes']}/{m['total_episodes']}",
        err=True,
    )


def _policy_train_options() -> type:
    from .policy.train_config import PolicyTrainConfig

    return PolicyTrainConfig


@app.command("train-policy")
@bind_options(_policy_train_options(), flags={"out": ("--out", "-o")})
def train_policy(
    options: OptionsFile = None,
    set_: SetOptions = None,
    debug: Debug = False,
    quiet: Quiet = False,
    values: dict[str, Any] | None = None,
) -> None:
    """Train a policy (SST or the ACT baseline) on a demonstration dataset by behaviour cloning
    (resumes). Every field of PolicyTrainConfig is a flag, or a key of the ``--options`` TOML file."""
    _set_flags(debug, quiet)
    from .policy.train import train_policy as run_train
    from .policy.train_config import PolicyTrainConfig

    with _user_errors():
        cfg = load_config(PolicyTrainConfig, options, list(set_ or []), values)
        cfg.validate()
        bar = _Progress("train-policy", unit="step")
        try:
            res = run_train(cfg, progress=bar)
        finally:
            bar.close()
    typer.echo(f"{cfg.out}: {res['step']} steps; loss {res['loss']:.4g}", err=True)


def _parse_episodes(value: str) -> tuple[int, int]:
    """``A:B`` (episodes A … B-1) or ``N`` (0 … N-1) → (start, count)."""
    try:
        if ":" in value:
            a, b = (int(x) for x in value.split(":"))
        else:
            a, b = 0, int(value)
    except ValueError:
        raise OptionError("--episodes", value, "expected A:B (episodes A..B-1) or N") from None
    if b <= a:
        raise OptionError("--episodes", value, "needs B > A")
    return a, b - a


def _parse_offset(value: str | None) -> tuple[float | None, float | None]:
    """``5mm,5deg`` → (5.0, 5.0); either part may be left out."""
    if value is None:
        return None, None
    mm = deg = 0.0
    for part in value.split(","):
        part = part.strip()
        try:
            if part.endswith("mm"):
                mm = float(part[:-2])
            elif part.endswith("deg"):
                deg = float(part[:-3])
            else:
                raise ValueError
        except ValueError:
            raise OptionError("--kinematic-offset", value, "expected e.g. 5mm,5deg") from None
    return mm, deg


@app.command("eval-policy")
def eval_policy(
    policy: Annotated[str, typer.Argument(help="A train-policy run folder, expert, or replay:DATASET.")],
    recipe: Annotated[Path, typer.Option("--recipe", "-r", help=RECIPE_HELP + " It needs a [demo] section.")],
    episodes: Annotated[str, typer.Option(help="Episodes A:B (A..B-1, the draws demos makes) or N (0..N-1).")] = "10",
    seed: Annotated[int | None, typer.Option(help="First episode index (with --episodes N: S..S+N-1).")] = None,
    region: Annotated[str | None, typer.Option(help="Only episodes drawn in this region (inner | outer).")] = None,
    ensemble_coeff: Annotated[float | None, typer.Option(help="m of w_i = exp(-m i) (default: the policy's).")] = None,
    ensemble_order: Annotated[
        str | None, typer.Option(help="oldest (ACT) | newest (the paper's literal reading).")
    ] = None,
    n_action_steps: Annotated[
        int | None, typer.Option(help="No ensembling: execute this many actions per chunk.")
    ] = None,
    kinematic_offset: Annotated[str | None, typer.Option(help="Constant pose error, e.g. 5mm,5deg.")] = None,
    max_steps: Annotated[int | None, typer.Option(help="Override demo.max_steps.")] = None,
    render: Annotated[bool, typer.Option(help="Render images (--no-render: expert and replay only).")] = True,
    strips: Annotated[bool, typer.Option(help="A PNG strip of frames per failed episode beside --out.")] = True,
    device: Annotated[str, typer.Option(help="cpu or cuda.")] = "cpu",
    out: Annotated[Path | None, typer.Option("--out", "-o", help="Result JSON.")] = None,
    set_: Annotated[list[str] | None, typer.Option("--set", help="Recipe override key=value (repeatable).")] = None,
    debug: Debug = False,
    quiet: Quiet = False,
) -> None:
    """Closed-loop rollouts of a policy on held-out episodes; prints `success k/N`, then per
    region and subtask."""
    _set_flags(debug, quiet)
    from .policy.evaluate import eval_policy as run_eval
    from .policy.evaluate import summary_text
    from .synth import load_recipe

    with _user_errors():
        rec = load_recipe(recipe, list(set_ or []))
        start, count = _parse_episodes(episodes)
        if seed is not None:
            if ":" in episodes:
                raise OptionError("--seed", seed, "give either --seed S with --episodes N, or --episodes A:B")
            start = seed
        mm, deg = _parse_offset(kinematic_offset)
        bar = _Progress("eval", unit="episode")

        def on_episode(_rec: dict[str, Any]) -> None:
            bar(1, count)

        try:
            res = run_eval(
                policy,
                rec,
                start,
                count,
                region=region,
                ensemble_coeff=ensemble_coeff,
                ensemble_order=ensemble_order,
                n_action_steps=n_action_steps,
                kinematic_offset_mm=mm,
                kinematic_offset_deg=deg,
                out=out,
                strips=strips,
                render=render,
                max_steps=max_steps,
                device=device,
                progress=on_episode,
            )
        finally:
            bar.close()
    typer.echo(summary_text(res))


@app.command()
def validate(
    root: Annotated[Path, typer.Argument(help="Dataset directory.")],
    rows_per_shard: Annotated[int, typer.Option(help="Rows per shard whose geometry is checked.")] = 2,
) -> None:
    """Check schema, manifest counts and checksums, and geometry; exit 1 on any defect."""
    from .dataset import is_lerobot_dataset, validate_dataset

    with _user_errors():
        if is_lerobot_dataset(root):
            from .demos import validate_demos

            defects: list[Any] = validate_demos(root)
        else:
            defects = list(validate_dataset(root, rows_per_shard=rows_per_shard))
    for d in defects:
        typer.echo(str(d))
    if defects:
        typer.echo(f"{root}: {len(defects)} defects", err=True)
        raise typer.Exit(1)
    typer.echo(f"{root}: ok")


@app.command()
def preview(
    root: Annotated[Path, typer.Argument(help="Dataset directory.")],
    output: Annotated[Path, typer.Option("-o", "--output", help="PNG to write.")] = Path("grid.png"),
    n: Annotated[int, typer.Option(help="Pairs to show.")] = 8,
) -> None:
    """Contact sheet: left RGB | right RGB | depth | instances, one pair per line; for a
    demonstration dataset a strip of frames per episode (PNG) or the first episode (.gif)."""
    from .dataset import is_lerobot_dataset, write_preview

    with _user_errors():
        if n < 1:
            raise OptionError("--n", n, "must be >= 1")
        if is_lerobot_dataset(root):
            from .demos import write_demo_preview

            write_demo_preview(root, output, n_episodes=n)
        elif write_preview(root, output, n) is None:
            raise DatasetError(root, "no shards to preview")
        typer.echo(str(output))


@app.command()
def info(root: Annotated[Path, typer.Argument(help="Dataset directory.")]) -> None:
    """Counts, sizes and statistics of every randomised numeric parameter."""
    from .dataset import dataset_info, is_lerobot_dataset

    with _user_errors():
        if is_lerobot_dataset(root):
            from .demos import demos_info

            typer.echo(demos_info(root))
        else:
            typer.echo(dataset_info(root))


@app.command()
def recipes() -> None:
    """List the recipes shipped with surgical3d (use one by name: --recipe quickstart)."""
    for name, path in shipped_recipes().items():
        first = next((ln.lstrip("# ").strip() for ln in path.read_text().splitlines() if ln.startswith("#")), "")
        typer.echo(f"{name:18s} {first}")


def main() -> None:
    """Console entry point."""
    app()


if __name__ == "__main__":
    main()

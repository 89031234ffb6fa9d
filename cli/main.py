"""The ``stylespeaker`` command line: a thin Typer layer over the Python API.

Every command turns bad input into exactly one line ``error: <path>: <problem>`` on stderr and
exit status 1 (usage errors keep Typer's status 2). Set ``STYLESPEAKER_DEBUG=1`` to get
tracebacks for unexpected failures.
"""

from __future__ import annotations

import functools
import os
import sys
from collections.abc import Callable
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Annotated, Any, TypeVar

import typer

from stylespeaker.common.device import resolve_device
from stylespeaker.common.errors import InputError
from stylespeaker.common.validate import check_alpha, check_fps

F = TypeVar("F", bound=Callable[..., Any])

app = typer.Typer(
    name="stylespeaker",
    help="Speech-driven 3D facial animation that adapts to unseen speakers (StyleSpeaker).\n\n"
         "Example: stylespeaker demo -o demo_out",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def _version() -> str:
    try:
        return version("stylespeaker")
    except PackageNotFoundError:  # running from a source tree without installing
        return "unknown"


def _version_callback(value: bool) -> None:
    if value:
        typer.echo(f"stylespeaker {_version()}")
        raise typer.Exit()


@app.callback()
def _main(
    version_: Annotated[bool, typer.Option("--version", callback=_version_callback,
                                           is_eager=True, help="Print the version.")] = False,
) -> None:
    """Speech-driven 3D facial animation that adapts to unseen speakers (StyleSpeaker)."""


def fail(path: str | os.PathLike[str], problem: str) -> typer.Exit:
    """Print the one-line error and return the Exit to raise."""
    typer.echo(f"error: {os.fspath(path)}: {' '.join(problem.split())}", err=True)
    return typer.Exit(1)


def cli_errors(fn: F) -> F:
    """Map InputError (and unexpected failures) to one stderr line and exit status 1."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except InputError as e:
            raise fail(e.path, e.problem) from None
        except KeyboardInterrupt:
            typer.echo("error: interrupted", err=True)
            raise typer.Exit(130) from None
        except (typer.Exit, typer.Abort, typer.BadParameter):
            raise  # usage errors keep Typer's exit status 2
        except Exception as e:  # noqa: BLE001 - last resort: never a traceback for users
            if os.environ.get("STYLESPEAKER_DEBUG"):
                raise
            raise fail(fn.__name__.replace("_", "-"),
                       f"internal error: {type(e).__name__}: {e} "
                       "(set STYLESPEAKER_DEBUG=1 for a traceback)") from None

    return wrapper  # type: ignore[return-value]


def _progress(quiet: bool, label: str):
    """A rich progress bar (only on a terminal and without --quiet); yields a callback
    ``cb(done, total)``."""
    import contextlib

    @contextlib.contextmanager
    def ctx():
        if quiet or not sys.stderr.isatty():
            yield None
            return
        from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

        with Progress(TextColumn(label), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                      TimeRemainingColumn(), transient=True) as prog:
            task = prog.add_task(label, total=None)

            def cb(done: int, total: int) -> None:
                prog.update(task, completed=done, total=total)

            yield cb

    return ctx()


Quiet = Annotated[bool, typer.Option("--quiet", "-q", help="No progress output.")]
Force = Annotated[bool, typer.Option("--force", help="Overwrite existing outputs.")]
Device = Annotated[str, typer.Option("--device", help="auto | cpu | cuda (default auto).")]


def _stage_progress(cb: Callable[[int, int], None] | None):
    """Adapt a ``cb(done, total)`` bar to the API's ``progress(stage, done, total)``."""
    return (lambda stage, done, total: cb(done, total)) if cb else None


@app.command(epilog="Example:\n\n  stylespeaker reconstruct talk.mp4 -o talk.npz "
                    "--report talk.json")
@cli_errors
def reconstruct(
    video: Annotated[Path, typer.Argument(help="A video of one talking face (mp4, avi, mpg, "
                                          "mov, webm); its audio is ignored.")],
    output: Annotated[Path, typer.Option("-o", "--output", help="The MeshSequence .npz.")],
    fps: Annotated[float, typer.Option("--fps", help="Output frame rate.")] = 30.0,
    report: Annotated[Path | None, typer.Option("--report", help="Also write a JSON report "
                                                "(detection, gaps, reprojection RMSE).")] = None,
    mirror: Annotated[bool, typer.Option(
        "--mirror/--no-mirror", help="Average the landmarks of each frame and of its mirror "
        "image (default; more accurate lips, ~2x the landmark time on one core).")] = True,
    device: Device = "auto",
    quiet: Quiet = False,
    force: Force = False,
) -> None:
    """Video → per-frame 3D face mesh in the canonical head frame (MediaPipe landmarks + a
    fit of the face model: head pose removed, one metric scale, the speaker's neutral face and
    per-frame rig weights), resampled to --fps from the container's timestamps."""
    from stylespeaker.reconstruction.reconstruct import reconstruct_to_file

    check_fps(fps)
    if output.suffix.lower() != ".npz":
        raise InputError(output, "the output must be a .npz file")
    with _progress(quiet, "reconstructing") as cb:
        seq, rep = reconstruct_to_file(
            video, output, fps=fps, report_path=report, force=force,
            device=resolve_device(device), mirror=mirror,
            progress=_stage_progress(cb))
    if not quiet:
        rmse = rep.get("reprojection_rmse_px", {})
        med = rmse.get("median") if isinstance(rmse, dict) else None
        msg = f"wrote {output}: {seq.num_frames} frames at {seq.fps:g} fps"
        if med is not None:
            msg += f", median reprojection RMSE {med:.2f} px"
        typer.echo(msg)
        for w in rep.get("warnings", []):
            typer.echo(f"warning: {w}", err=True)


@app.command(epilog="Example:\n\n  stylespeaker render talk.npz -o talk.mp4 --audio talk.wav")
@cli_errors
def render(
    meshseq: Annotated[Path, typer.Argument(help="A MeshSequence .npz file.")],
    output: Annotated[Path, typer.Option("-o", "--output", help="The .mp4 to write.")],
    audio: Annotated[Path | None, typer.Option("--audio", help="Audio to mux (any format "
                                               "ffmpeg reads), aligned to frame 0.")] = None,
    size: Annotated[int, typer.Option("--size", help="Image size in pixels.")] = 512,
    textured: Annotated[bool, typer.Option("--textured/--shaded", help="Texture the default "
                                           "face model's mesh (468 vertices only).")] = False,
    device: Device = "auto",
    quiet: Quiet = False,
    force: Force = False,
) -> None:
    """Render a MeshSequence to an H.264 mp4 (512×512, smooth shaded), optionally with audio."""
    from stylespeaker.common.fileio import check_output
    from stylespeaker.reconstruction.mesh_sequence import load_mesh_sequence
    from stylespeaker.reconstruction.render import render_mesh_sequence

    if output.suffix.lower() != ".mp4":
        raise InputError(output, "the output must be an .mp4 file")
    seq = load_mesh_sequence(meshseq)
    if audio is not None and not audio.is_file():
        raise InputError(audio, "file not found")
    check_output(output, force)
    kwargs: dict[str, Any] = {}
    if textured:
        from stylespeaker.reconstruction.face_model import astronaut_texture, load_face_model

        fm = load_face_model()
        if seq.num_vertices != fm.num_vertices:
            raise InputError(meshseq, f"--textured needs the default face model's "
                             f"{fm.num_vertices} vertices, this sequence has {seq.num_vertices}")
        kwargs.update(uv=fm.arrays.uv, texture=astronaut_texture())
    with _progress(quiet, "rendering") as cb:
        render_mesh_sequence(seq, output, audio=audio, size=size, force=force, progress=cb,
                             device=resolve_device(device), **kwargs)
    if not quiet:
        typer.echo(f"wrote {output}")


def checkpoint_or_default(checkpoint: Path | None) -> Path:
    """``--checkpoint``, else the one shipped inside the package (InputError naming
    ``--checkpoint`` when none is shipped)."""
    from stylespeaker.model.checkpoint import default_checkpoint

    return checkpoint if checkpoint is not None else default_checkpoint()


CheckpointOpt = Annotated[Path | None, typer.Option(
    "--checkpoint", help="Checkpoint directory (default: the one shipped in the package).")]
DatasetOpt = Annotated[str, typer.Option(
    "--dataset", help="auto (metadata.json) | synthetic | vocaset | biwi | generic.")]


def _stage_bar(quiet: bool):
    """Like :func:`_progress`, but yields ``cb(stage, done, total)`` and shows the stage."""
    import contextlib

    @contextlib.contextmanager
    def ctx():
        if quiet or not sys.stderr.isatty():
            yield None
            return
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

        with Progress(TextColumn("{task.description:<12}"), BarColumn(),
                      TextColumn("{task.completed}/{task.total}"), TimeElapsedColumn(),
                      transient=True) as prog:
            task = prog.add_task("demo", total=None)

            def cb(stage: str, done: int, total: int) -> None:
                prog.update(task, description=stage, completed=done, total=total or None)

            yield cb

    return ctx()


@app.command(epilog="Examples:\n\n  stylespeaker demo -o demo_out\n\n"
             "  stylespeaker demo -o demo_out --force --checkpoint runs/default/best\n\n"
             "  stylespeaker demo -o showcase --showcase   # the face-model showcase only")
@cli_errors
def demo(
    output: Annotated[Path, typer.Option("-o", "--output", help="Output folder (must not "
                                         "exist unless --force).")] = Path("demo_out"),
    showcase: Annotated[bool, typer.Option("--showcase", help="Only render the face-model "
                                           "showcase (every blendshape on the textured "
                                           "template; no checkpoint needed).")] = False,
    checkpoint: CheckpointOpt = None,
    device: Device = "auto",
    quiet: Quiet = False,
    force: Force = False,
) -> None:
    """The offline demo, on media it generates itself: a synthetic unseen speaker's reference
    video and a TTS speech wav → reconstruct → extract-style → animate (npz, textured mp4
    with the speech, glb) → inspect (table and plot). Prints where every output is."""
    if showcase:
        from stylespeaker.reconstruction.showcase import render_showcase

        with _progress(quiet, "rendering showcase") as cb:
            paths = render_showcase(output, force=force, progress=cb)
        if not quiet:
            for kind, p in paths.items():
                typer.echo(f"{kind}: {p}")
        return
    from stylespeaker.adapt.demo import run_demo

    dev = resolve_device(device)
    with _stage_bar(quiet) as cb:   # checkpoint None → the shipped one (after the output check)
        paths = run_demo(output, checkpoint=checkpoint, device=dev, force=force, progress=cb)
    if not quiet:
        typer.echo(paths["inspect_table"].read_text().rstrip("\n"))
        for kind, p in paths.items():
            typer.echo(f"{kind}: {p}")


@app.command(epilog="Examples:\n\n  stylespeaker train data/synth -o runs/default\n\n"
             "  stylespeaker train data/synth data/grid_s1 -o runs/mixed   # two corpora\n\n"
             "  stylespeaker train data/synth -o runs/default --resume   # after a stop\n\n"
             "  torchrun --nproc_per_node 2 -m stylespeaker.cli train data/synth -o runs/ddp")
@cli_errors
def train(
    data_dir: Annotated[list[Path], typer.Argument(help="One or more corpora (metadata.json, "
                                                   "or FaceFormer layout with --dataset), "
                                                   "trained on together.")],
    output: Annotated[Path, typer.Option("-o", "--output", help="Training folder: best/, "
                                         "last/, train_log.jsonl, resume state.")],
    config: Annotated[Path | None, typer.Option("--config", help="TrainConfig JSON (unknown "
                                                "keys are refused).")] = None,
    resume: Annotated[bool, typer.Option("--resume", help="Continue a stopped run where it "
                                         "left off.")] = False,
    dataset: DatasetOpt = "auto",
    device: Device = "auto",
    quiet: Quiet = False,
    force: Force = False,
) -> None:
    """Train StyleSpeaker (seeded, resumable, validation each epoch, best checkpoint kept)."""
    from stylespeaker.model.train import is_main_process
    from stylespeaker.model.train import train as run_training

    if config is not None and not config.is_file():
        raise InputError(config, "file not found")
    quiet = quiet or not is_main_process()   # under torchrun only rank 0 reports
    with _progress(quiet, "training") as cb:
        def on_step(p) -> None:
            if cb:
                cb(p.global_step, p.total_steps)

        best = run_training(list(data_dir), output, config=config, resume=resume,
                            device=resolve_device(device), progress=on_step, dataset=dataset,
                            force=force)
    if not quiet:
        typer.echo(f"best checkpoint: {best}")


@app.command("train-closure", epilog="Example:\n\n  stylespeaker train-closure runs/default/best "
             "data/synth data/grid_s1 -o runs/default/closure")
@cli_errors
def train_closure_cmd(
    checkpoint: Annotated[Path, typer.Argument(help="A checkpoint with a frozen audio encoder "
                                               "(audio.kind whisper).")],
    data_dir: Annotated[list[Path], typer.Argument(help="Corpora with phone timings "
                                                   "(phonemes/): corpus synth, corpus grid.")],
    output: Annotated[Path, typer.Option("-o", "--output", help="The new checkpoint "
                                         "directory (the input's weights + the detector).")],
    epochs: Annotated[int, typer.Option("--epochs", min=1, help="Passes over the "
                                        "sequences.")] = 8,
    feature_cache: Annotated[Path | None, typer.Option(
        "--feature-cache", help="Folder of cached frozen features (default: beside -o; a "
                                "training run's OUT/features can be reused).")] = None,
    quiet: Quiet = False,
    force: Force = False,
) -> None:
    """Add a bilabial closure detector to a checkpoint (docs/training.md): the lips then close
    at the /p b m/ it hears."""
    from stylespeaker.model.closure import ClosureTrainConfig, train_closure

    out = train_closure(checkpoint, list(data_dir), output, ClosureTrainConfig(epochs=epochs),
                        feature_cache=feature_cache, force=force,
                        log=None if quiet else typer.echo)
    if not quiet:
        typer.echo(f"checkpoint with closure detector: {out}")


@app.command(epilog="Examples:\n\n  stylespeaker evaluate data/synth --split test-b\n\n"
             "  stylespeaker evaluate data/synth --checkpoint runs/default/best --json "
             "-o metrics.json")
@cli_errors
def evaluate(
    data_dir: Annotated[Path, typer.Argument(help="A corpus with test splits.")],
    split: Annotated[str, typer.Option("--split", help="test-a (seen speakers) | test-b "
                                       "(unseen) | val.")] = "test-a",
    output: Annotated[Path | None, typer.Option("-o", "--output", help="Write the metrics "
                                                "JSON here.")] = None,
    json_out: Annotated[bool, typer.Option("--json", help="Print JSON instead of a "
                                           "table.")] = False,
    checkpoint: CheckpointOpt = None,
    dataset: DatasetOpt = "auto",
    device: Device = "auto",
    quiet: Quiet = False,
    force: Force = False,
) -> None:
    """Score a checkpoint on a test split with every metric of the contract (LVE, FVE, FDD,
    FDTW, FFE), using the reference protocol (Test-A: a training sentence of the speaker;
    Test-B: one fixed sentence per unseen speaker, not scored)."""
    import json

    from stylespeaker.common.fileio import check_output
    from stylespeaker.model.datasets import open_dataset
    from stylespeaker.model.evaluate import evaluate as run_eval
    from stylespeaker.model.evaluate import metrics_table_markdown, write_metrics
    from stylespeaker.model.inference import InferenceModel

    if split not in ("test-a", "test-b", "val"):
        raise InputError("--split", f"unknown split {split!r} (use test-a, test-b or val)")
    if output is not None:
        check_output(output, force)
    im = InferenceModel.load(checkpoint_or_default(checkpoint), resolve_device(device))
    index = open_dataset(data_dir, dataset=dataset)
    ckpt = im.checkpoint
    with _progress(quiet, f"evaluating {split}") as cb:
        result = run_eval(im, index, split, progress=_stage_progress(cb),
                          checkpoint=str(ckpt.path), speakers=list(ckpt.speakers))
    if output is not None:
        write_metrics(result, output, force=force)
    if json_out:
        typer.echo(json.dumps(result))
    elif not quiet:
        typer.echo(metrics_table_markdown([result]))


def _report_batch(result) -> None:
    """Print a batch's per-file errors (one line each) and exit 1 if there were any."""
    for w in result.warnings:
        typer.echo(f"warning: {w}", err=True)
    for path, problem in result.errors:
        typer.echo(f"error: {os.fspath(path)}: {problem}", err=True)
    if result.errors:
        raise typer.Exit(1)


@app.command("extract-style", epilog="Examples:\n\n  stylespeaker extract-style talk.mp4 -o "
             "talk_style.json\n\n  stylespeaker extract-style a.mp4 b.npz -o me.json --name me"
             "   # pooled into ONE style\n\n  stylespeaker extract-style --batch videos/ -o "
             "styles/   # one style per video")
@cli_errors
def extract_style_cmd(
    inputs: Annotated[list[Path] | None, typer.Argument(help="Videos or MeshSequence .npz "
                                                        "files of ONE speaker.")] = None,
    output: Annotated[Path, typer.Option("-o", "--output", help="STYLE.json (or a folder "
                                         "with --batch).")] = Path("style.json"),
    name: Annotated[str | None, typer.Option("--name", help="Style name.")] = None,
    batch: Annotated[Path | None, typer.Option("--batch", help="A folder: one style per "
                                               "video.")] = None,
    checkpoint: CheckpointOpt = None,
    device: Device = "auto",
    quiet: Quiet = False,
    force: Force = False,
) -> None:
    """Extract a speaker's style (S_r, π and neutral face) from reference video(s), no
    fine-tuning."""
    from stylespeaker.adapt.extract import extract_style, extract_styles_batch, load_model
    from stylespeaker.common.fileio import check_output

    ckpt = checkpoint_or_default(checkpoint)
    dev = resolve_device(device)
    if batch is not None:
        if inputs:
            raise InputError(batch, "give either --batch FOLDER or input files, not both")
        im = load_model(ckpt, dev)
        with _progress(quiet, "extracting styles") as cb:
            result = extract_styles_batch(batch, output, im, force=force,
                                          progress=_stage_progress(cb))
        if not quiet:
            typer.echo(f"wrote {len(result.written)} styles into {output}")
        _report_batch(result)
        return
    if not inputs:
        raise InputError("INPUT", "give at least one video or .npz (or --batch FOLDER)")
    check_output(output, force)
    im = load_model(ckpt, dev)
    with _progress(quiet, "extracting style") as cb:
        style = extract_style(list(inputs), im, name=name, progress=_stage_progress(cb))
    style.save(output, force=force)
    if not quiet:
        typer.echo(f"wrote {output} ({style.frames} reference frames)")


def _parse_weights(weights: str | None, n: int) -> list[float] | None:
    """``--weights 0.7,0.3`` → [0.7, 0.3] (one per ``--style``)."""
    if weights is None:
        return None
    try:
        w = [float(x) for x in weights.split(",")]
    except ValueError:
        raise InputError("--weights", f"not a comma-separated list of numbers: "
                         f"{weights!r}") from None
    if len(w) != n:
        raise InputError("--weights", f"{len(w)} weights for {n} styles")
    return w


TargetOpt = Annotated[Path | None, typer.Option(
    "--target", help="Animate this head mesh (obj, ply, glb) instead of the face model.")]
LandmarksOpt = Annotated[Path | None, typer.Option(
    "--landmarks", help="The target's vertex index of each named face point (docs/retarget.md). "
                        "Without it the face is found automatically (renders from +z, -z, "
                        "+x, -x, -y, +y and MediaPipe landmarks); use it when that fails.")]


def _retarget_setup(target: Path, landmarks: Path | None, style: Path, report: Path,
                    force: bool) -> Any:
    """``--target``: check ``report`` (retarget.json) before any work, then
    register the style's neutral face onto the head once; returns the RetargetPlan (its
    report is written by :func:`_write_retarget_report` once the animation is written)."""
    from stylespeaker.adapt.retarget import plan_from_files
    from stylespeaker.adapt.style_file import load_style
    from stylespeaker.common.fileio import check_output

    check_output(report, force)
    return plan_from_files(target, load_style(style).template, landmarks, source=str(style))


def _onto(plan: Any, fmt: str) -> Any:
    """The sequence → the target head (with rig weights first where glb/csv need them)."""
    if plan is None:
        return None
    from stylespeaker.adapt.retarget import with_rig_weights

    if fmt.lower() in ("glb", "csv"):
        return lambda seq: plan.apply(with_rig_weights(seq))
    return plan.apply


def _target_rig(plan: Any, fmt: str) -> Any:
    """The rig on the target head for the glb/csv exports (None otherwise)."""
    return plan.rig_on_target() if plan is not None and fmt.lower() in ("glb", "csv") else None


def _write_retarget_report(plan: Any, report: Path, force: bool, quiet: bool) -> None:
    from stylespeaker.adapt.retarget import write_report

    write_report(plan.report, report, force=force)
    if not quiet:
        typer.echo(f"wrote {report}")
        for w in plan.report.warnings:
            typer.echo(f"warning: {w}", err=True)


def _animate_batch(batch: Path, style: list[Path], output: Path, fmt: str | None,
                   w: list[float] | None, alpha: float | None, fps: float | None,
                   target: Path | None, landmarks: Path | None, ckpt: Path, dev: Any,
                   quiet: bool, force: bool) -> None:
    """``animate --batch``: every audio file of a folder (optionally onto ``--target``)."""
    from stylespeaker.adapt.animate import animate_batch
    from stylespeaker.adapt.exports import FORMATS
    from stylespeaker.adapt.extract import load_model

    if fmt is None:
        raise typer.BadParameter("--batch needs --format", param_hint="--format")
    if fmt.lower() not in FORMATS:
        raise typer.BadParameter(f"unknown format {fmt!r}", param_hint="--format")
    report = output / "retarget.json"
    plan = None if target is None else _retarget_setup(target, landmarks, style[0], report,
                                                       force)
    im = load_model(ckpt, dev, alpha=alpha)
    with _progress(quiet, "animating") as cb:
        result = animate_batch(batch, style, output, fmt, im, weights=w, fps=fps, force=force,
                               progress=_stage_progress(cb), post=_onto(plan, fmt),
                               face_model=_target_rig(plan, fmt))
    if plan is not None and result.written:
        _write_retarget_report(plan, report, force, quiet)
    if not quiet:
        typer.echo(f"wrote {len(result.written)} animations into {output}")
    _report_batch(result)


@app.command(epilog="Examples:\n\n  stylespeaker animate speech.wav --style me.json -o out.mp4"
             "\n\n  stylespeaker animate speech.mp3 --style a.json --style b.json --weights "
             "0.7,0.3 -o out.glb\n\n  stylespeaker animate --batch speech/ --style me.json -o "
             "out/ --format csv")
@cli_errors
def animate(
    audio: Annotated[Path | None, typer.Argument(help="Speech audio (wav, flac, ogg, mp3, m4a; "
                                                 "any rate).")] = None,
    style: Annotated[list[Path] | None, typer.Option("--style", help="STYLE.json (repeat to "
                                                     "mix).")] = None,
    output: Annotated[Path | None, typer.Option("-o", "--output", help="Output file (or "
                                                "folder with --batch).")] = None,
    fmt: Annotated[str | None, typer.Option("--format", help="npz|npy|mp4|obj|ply|glb|csv|pc2 "
                                            "(default: from the suffix).")] = None,
    weights: Annotated[str | None, typer.Option("--weights", help="Mixing weights, e.g. "
                                                "0.7,0.3.")] = None,
    alpha: Annotated[float | None, typer.Option("--alpha", help="α of eq. 2 (audio condition "
                                                "strength; default: the checkpoint's).")] = None,
    fps: Annotated[float | None, typer.Option("--fps", help="Output frame rate (default: "
                                              "the model's).")] = None,
    batch: Annotated[Path | None, typer.Option("--batch", help="A folder of audio "
                                               "files.")] = None,
    target: TargetOpt = None,
    landmarks: LandmarksOpt = None,
    checkpoint: CheckpointOpt = None,
    device: Device = "auto",
    quiet: Quiet = False,
    force: Force = False,
) -> None:
    """Animate any speech in a style: the speaker's own neutral face plus predicted motion
    (or, with --target, the user's own head mesh; a retarget.json report goes beside OUT)."""
    from stylespeaker.adapt.animate import animate as run_animate
    from stylespeaker.adapt.exports import export, resolve_format
    from stylespeaker.adapt.extract import load_model
    from stylespeaker.common.fileio import check_output

    if not style:
        raise InputError("--style", "give at least one --style STYLE.json")
    if output is None:
        raise InputError("-o", "give the output with -o OUT")
    if fps is not None:
        check_fps(fps)
    w = _parse_weights(weights, len(style))
    if alpha is not None:
        check_alpha(alpha)
    if landmarks is not None and target is None:
        raise InputError("--landmarks", "only with --target HEAD")
    ckpt = checkpoint_or_default(checkpoint)
    dev = resolve_device(device)
    if batch is not None:
        if audio is not None:
            raise InputError(batch, "give either --batch FOLDER or one audio file, not both")
        _animate_batch(batch, list(style), output, fmt, w, alpha, fps, target, landmarks, ckpt,
                       dev, quiet, force)
        return
    if audio is None:
        raise InputError("AUDIO", "give an audio file (or --batch FOLDER)")
    try:
        f = resolve_format(output, fmt)
    except ValueError as e:
        raise typer.BadParameter(str(e), param_hint="--format") from None
    check_output(output, force)
    report = output.parent / "retarget.json"
    plan = None if target is None else _retarget_setup(target, landmarks, style[0], report,
                                                       force)
    im = load_model(ckpt, dev, alpha=alpha)
    with _progress(quiet, "animating") as cb:
        seq = run_animate(audio, list(style), im, weights=w, fps=fps,
                          progress=_stage_progress(cb),
                          on_warning=lambda m: typer.echo(f"warning: {m}", err=True))
    if plan is not None:
        seq = _onto(plan, f)(seq)
    export(seq, output, fmt, audio=audio, force=force, device=im.device,
           face_model=_target_rig(plan, f))
    if plan is not None:
        _write_retarget_report(plan, report, force, quiet)
    if not quiet:
        typer.echo(f"wrote {output}: {seq.num_frames} frames at {seq.fps:g} fps")


@app.command(epilog="Examples:\n\n  stylespeaker retarget anim.npz --target head.obj "
             "-o head.pc2   (face found automatically)\n\n  stylespeaker retarget anim.npz "
             "--target head.obj --landmarks head_points.json -o head.pc2\n\n  "
             "stylespeaker retarget anim.npz --target head.glb --landmarks head_points.txt "
             "-o head.mp4 --audio speech.wav")
@cli_errors
def retarget(
    meshseq: Annotated[Path, typer.Argument(help="A MeshSequence .npz on the face model "
                                            "(from animate or reconstruct).")],
    target: Annotated[Path, typer.Option("--target", help="The head mesh to animate (obj, "
                                         "ply, glb).")],
    output: Annotated[Path, typer.Option("-o", "--output", help="npz | pc2 | mp4 | npy | csv, "
                                         "or an obj/ply frame folder; retarget.json goes "
                                         "beside it.")],
    landmarks: LandmarksOpt = None,
    fmt: Annotated[str | None, typer.Option("--format", help="Output format (default: from "
                                            "the suffix).")] = None,
    audio: Annotated[Path | None, typer.Option("--audio", help="Audio to mux into an "
                                               "mp4.")] = None,
    device: Device = "auto",
    quiet: Quiet = False,
    force: Force = False,
) -> None:
    """Move the user's own head mesh with an animation: every frame has the target's own
    vertices and faces; only the face region moves, fading out to the rest of the head."""
    from stylespeaker.adapt.exports import export, resolve_format
    from stylespeaker.adapt.retarget import (
        load_target,
        plan_retarget,
        read_landmarks,
    )
    from stylespeaker.common.fileio import check_output
    from stylespeaker.reconstruction.mesh_sequence import load_mesh_sequence

    try:
        f = resolve_format(output, fmt)
    except ValueError as e:
        raise typer.BadParameter(str(e), param_hint="--format") from None
    report = output.parent / "retarget.json"
    for p in (output, report):
        check_output(p, force)
    if audio is not None and not audio.is_file():
        raise InputError(audio, "file not found")
    seq = load_mesh_sequence(meshseq)
    mesh = load_target(target)
    lm = read_landmarks(landmarks, mesh) if landmarks is not None else None
    plan = plan_retarget(seq.template, mesh, lm, source=str(meshseq))
    out = _onto(plan, f)(seq)
    export(out, output, f, audio=audio, force=force, device=resolve_device(device),
           face_model=_target_rig(plan, f))
    _write_retarget_report(plan, report, force, quiet)
    if not quiet:
        typer.echo(f"wrote {output}: {out.num_frames} frames of {out.num_vertices} vertices")


@app.command(epilog="Examples:\n\n  stylespeaker inspect me.json\n\n  stylespeaker inspect "
             "a.json b.json --plot styles.png\n\n  stylespeaker inspect a.json --json")
@cli_errors
def inspect(
    styles: Annotated[list[Path], typer.Argument(help="STYLE.json files.")],
    json_out: Annotated[bool, typer.Option("--json", help="Print JSON instead of "
                                           "tables.")] = False,
    plot: Annotated[Path | None, typer.Option("--plot", help="Write a PNG: π heatmap and "
                                              "style map.")] = None,
    checkpoint: CheckpointOpt = None,
    device: Device = "auto",
    quiet: Quiet = False,
    force: Force = False,
) -> None:
    """Show each style's primitive weights π, its top primitives and the nearest training
    speakers; optionally plot a π heatmap and a style map."""
    import json

    from stylespeaker.adapt.extract import load_model
    from stylespeaker.adapt.inspect import format_table, inspect_styles, plot_styles
    from stylespeaker.common.fileio import check_output

    if plot is not None:
        check_output(plot, force)
    ckpt = checkpoint_or_default(checkpoint)
    im = load_model(ckpt, resolve_device(device))
    rows = inspect_styles(list(styles), im)
    if plot is not None:
        plot_styles(list(styles), im, plot, force=force)
    if json_out:
        typer.echo(json.dumps(rows))
    elif not quiet:
        typer.echo(format_table(rows))
        if plot is not None:
            typer.echo(f"wrote {plot}")


@app.command("av-offset", epilog="Examples:\n\n  stylespeaker av-offset talk.mp4\n\n  "
             "stylespeaker av-offset talk.mp4 --fix-audio talk_synced.wav\n\n  stylespeaker "
             "av-offset talk.npz --audio talk.mp4 --json")
@cli_errors
def av_offset_cmd(
    video: Annotated[Path, typer.Argument(help="A talking video, or its reconstruction "
                                          "(.npz, then --audio).")],
    audio: Annotated[Path | None, typer.Option("--audio", help="The audio (or the video it "
                                               "came from); default: VIDEO's own.")] = None,
    max_offset_ms: Annotated[float, typer.Option("--max-offset-ms", help="Largest offset "
                                                 "searched, either way.")] = 400.0,
    fix_audio: Annotated[Path | None, typer.Option("--fix-audio", help="Write the audio "
                                                   "shifted into sync with the video's first "
                                                   "frame (.wav).")] = None,
    json_out: Annotated[bool, typer.Option("--json", help="Print JSON.")] = False,
    checkpoint: CheckpointOpt = None,
    device: Device = "auto",
    quiet: Quiet = False,
    force: Force = False,
) -> None:
    """Find how far a talking video's audio is out of sync with its picture (the model reads
    the lips from the audio; its inner-lip gap is matched against the reconstruction's)."""
    import json

    import soundfile as sf

    from stylespeaker.adapt.extract import load_model
    from stylespeaker.common.fileio import atomic_path, check_output
    from stylespeaker.model.sync import estimate_av_offset
    from stylespeaker.reconstruction.mesh_sequence import load_mesh_sequence
    from stylespeaker.reconstruction.video import extract_audio

    if fix_audio is not None:
        if fix_audio.suffix.lower() != ".wav":
            raise InputError(fix_audio, "--fix-audio must be a .wav file")
        check_output(fix_audio, force)
    if max_offset_ms <= 0:
        raise InputError("--max-offset-ms", f"must be positive, got {max_offset_ms:g}")
    is_npz = video.suffix.lower() == ".npz"
    if is_npz and audio is None:
        raise InputError(video, "a reconstruction has no audio: give --audio")
    im = load_model(checkpoint_or_default(checkpoint), resolve_device(device))
    sr = im.sample_rate
    if is_npz:
        # the audio's sample 0 is taken as the reconstruction's frame 0
        seq = load_mesh_sequence(video)
        samples, _ = extract_audio(audio, sr=sr)
    else:
        from stylespeaker.model.corpus.from_videos import aligned_audio
        from stylespeaker.reconstruction.reconstruct import reconstruct_video

        with _progress(quiet, "reconstructing") as cb:
            seq, _ = reconstruct_video(video, fps=im.fps, device=im.device,
                                       progress=_stage_progress(cb))
        if audio is None:
            # frame 0 is the first video frame, which may start after the audio stream
            # (talk_1.mp4: 33 ms): the audio from that instant, as long as the video
            samples, _ = aligned_audio(video, seq.num_frames, seq.fps, sr=sr)
        else:
            samples, _ = extract_audio(audio, sr=sr)
    off = estimate_av_offset(seq, samples, sr, im, max_offset_s=max_offset_ms / 1000)
    if fix_audio is not None:
        with atomic_path(fix_audio, force) as tmp:
            sf.write(tmp, off.align(samples, sr), sr, subtype="FLOAT", format="WAV")
    if json_out:
        typer.echo(json.dumps({"video": str(video), "offset_s": off.offset_s,
                               "frames": off.frames, "fps": off.fps, "r": off.r,
                               "r_zero": off.r_zero}))
    elif not quiet:
        ms = 1000 * off.offset_s
        how = "in sync" if off.frames == 0 else \
            f"audio {abs(ms):.0f} ms {'late' if ms > 0 else 'early'}"
        typer.echo(f"{video}: {how} ({off.frames:+d} frames at {off.fps:g} fps); lip-gap r "
                   f"{off.r:.2f} there, {off.r_zero:.2f} at 0")
        if fix_audio is not None:
            typer.echo(f"wrote {fix_audio}")


corpus_app = typer.Typer(help="Build training corpora (synthetic, or from talking videos).",
                         no_args_is_help=True)
app.add_typer(corpus_app, name="corpus")


@corpus_app.command("synth", epilog="Examples:\n\n  stylespeaker corpus synth data/synth\n\n"
                    "  stylespeaker corpus synth data/tiny --small --seed 3\n\n"
                    "  stylespeaker corpus synth data/synth_mixed --tts mixed")
@cli_errors
def corpus_synth(
    outdir: Annotated[Path, typer.Argument(help="Output folder (FaceFormer layout + "
                                           "metadata.json).")],
    speakers: Annotated[int, typer.Option("--speakers", help="Seen speakers (train/val/"
                                          "Test-A).")] = 36,
    unseen: Annotated[int, typer.Option("--unseen", help="Unseen speakers (Test-B).")] = 8,
    sentences: Annotated[int, typer.Option("--sentences", help="Sentences per speaker.")] = 40,
    seed: Annotated[int, typer.Option("--seed", help="Random seed (same seed, same "
                                      "bytes).")] = 0,
    small: Annotated[bool, typer.Option("--small", help="A tiny corpus for tests (4 + 2 "
                                        "speakers x 6 sentences).")] = False,
    fps: Annotated[float, typer.Option("--fps", help="Motion frame rate.")] = 30.0,
    augment: Annotated[bool, typer.Option("--augment", help="Degrade the audio (noise, "
                                          "reverb, band-limit, codec, gain).")] = False,
    voices: Annotated[str, typer.Option("--voices", help="speaker: one voice per speaker; "
                                        "utterance: a voice per utterance, independent of "
                                        "the motion style.")] = "speaker",
    tts: Annotated[str, typer.Option("--tts", help="espeak: every speaker by espeak-ng; "
                                     "piper: by the Piper neural voice (extra `piper`); "
                                     "mixed: every other seen and unseen speaker by "
                                     "Piper.")] = "espeak",
    quiet: Quiet = False,
    force: Force = False,
) -> None:
    """Generate the synthetic talking-face corpus: espeak-ng speech with phoneme timings,
    articulated rig motion, per-speaker styles and per-utterance speech conditions."""
    from stylespeaker.model.corpus.synth import synth_corpus

    for name, val in (("--speakers", speakers), ("--unseen", unseen), ("--sentences", sentences)):
        if val < 0 or (name != "--unseen" and val == 0):
            raise InputError(name, f"must be positive, got {val}")
    check_fps(fps)
    with _progress(quiet, "synthesising") as cb:
        out = synth_corpus(outdir, speakers=speakers, unseen=unseen, sentences=sentences,
                           seed=seed, small=small, fps=fps, augment=augment, force=force,
                           progress=_stage_progress(cb), voices=voices,
                           tts=tts)
    if not quiet:
        typer.echo(f"wrote {out}")


@corpus_app.command("from-videos", epilog="Example:\n\n  stylespeaker corpus from-videos "
                    "videos/ data/from_videos   # videos/<speaker>/<clip>.mp4")
@cli_errors
def corpus_from_videos_cmd(
    video_dir: Annotated[Path, typer.Argument(help="VIDEO_DIR/<speaker>/<clip>.<ext>; an "
                                              "optional unseen.txt lists Test-B speakers.")],
    outdir: Annotated[Path, typer.Argument(help="Output folder.")],
    fps: Annotated[float, typer.Option("--fps", help="Motion frame rate.")] = 30.0,
    av_sync: Annotated[bool, typer.Option(
        "--av-sync", help="Find each clip's audio–video offset with --checkpoint (default: "
        "the shipped model) and remove it from the clip's audio.")] = False,
    checkpoint: CheckpointOpt = None,
    device: Device = "auto",
    quiet: Quiet = False,
    force: Force = False,
) -> None:
    """Build a corpus from talking videos (front end → meshes, audio extracted), the way
    3D-MEAD was made."""
    from stylespeaker.model.corpus.from_videos import corpus_from_videos

    check_fps(fps)
    if checkpoint is not None and not av_sync:
        raise InputError(checkpoint, "--checkpoint is only used with --av-sync")
    dev = resolve_device(device)
    with _progress(quiet, "reconstructing clips") as cb:
        out = corpus_from_videos(video_dir, outdir, fps=fps, force=force, device=dev,
                                 progress=_stage_progress(cb),
                                 av_sync=checkpoint_or_default(checkpoint) if av_sync
                                 else None)
    if not quiet:
        typer.echo(f"wrote {out}")


@corpus_app.command("grid", epilog="Example:\n\n  stylespeaker corpus grid data/grid_s1 "
                    "data/grid_corpus --reconstructions cache/grid_s1_recon\n\n"
                    "  # data/grid_s1/align/<id>.align, data/grid_s1/video/<id>.mpg")
@cli_errors
def corpus_grid_cmd(
    grid_dir: Annotated[Path, typer.Argument(help="One GRID speaker: align/<id>.align and "
                                             "video/<id>.mpg; the folder name is the "
                                             "subject.")],
    outdir: Annotated[Path, typer.Argument(help="Output folder.")],
    fps: Annotated[float, typer.Option("--fps", help="Motion frame rate.")] = 30.0,
    reconstructions: Annotated[Path | None, typer.Option(
        "--reconstructions", help="Folder of precomputed <id>.npz MeshSequences at --fps "
        "(clips without one are reconstructed).")] = None,
    no_compensation: Annotated[bool, typer.Option(
        "--no-compensation", help="Keep the front end's lips as they are (no closure at "
        "the aligned /p b m/).")] = False,
    device: Device = "auto",
    quiet: Quiet = False,
    force: Force = False,
) -> None:
    """Build a corpus from one GRID speaker (front end → meshes, lips closed at the aligned
    bilabials); test-a is the lip-sync benchmark's held-out split."""
    from stylespeaker.model.corpus.grid_corpus import ClosureCompensation, corpus_from_grid

    check_fps(fps)
    comp = ClosureCompensation(enabled=not no_compensation)
    with _progress(quiet, "building GRID corpus") as cb:
        out = corpus_from_grid(grid_dir, outdir, fps=fps, reconstructions=reconstructions,
                               compensation=comp, force=force, device=resolve_device(device),
                               progress=_stage_progress(cb))
    if not quiet:
        typer.echo(f"wrote {out}")


@corpus_app.command("pseudo-speakers", epilog="Example:\n\n  stylespeaker corpus "
                    "pseudo-speakers data/grid_corpus data/grid_pseudo --speakers 24\n\n"
                    "  stylespeaker train data/synth data/grid_corpus data/grid_pseudo -o "
                    "runs/style")
@cli_errors
def corpus_pseudo_speakers_cmd(
    source: Annotated[Path, typer.Argument(help="A one-speaker corpus made from real video "
                                           "(corpus grid).")],
    outdir: Annotated[Path, typer.Argument(help="Output folder.")],
    speakers: Annotated[int, typer.Option("--speakers", min=1, help="Pseudo-speakers to "
                                          "make.")] = 24,
    train_per_speaker: Annotated[int, typer.Option(
        "--train-per-speaker", min=1, help="Train sentences each draws.")] = 90,
    val_per_speaker: Annotated[int, typer.Option(
        "--val-per-speaker", min=0, help="Val sentences each draws.")] = 10,
    seed: Annotated[int, typer.Option("--seed", help="Styles' and subsets' seed.")] = 0,
    keep_rest: Annotated[bool, typer.Option(
        "--keep-rest", help="Scale the motion about the source's mean displacement (the "
        "pseudo-speakers keep its held expression).")] = False,
    rest_range: Annotated[tuple[float, float], typer.Option(
        "--rest-range", help="Draw each speaker's share of the source's held expression that "
        "stays unscaled uniformly in LO HI (0 0 = none, the default; --keep-rest = 1 for "
        "all).")] = (0.0, 0.0),
    quiet: Quiet = False,
    force: Force = False,
) -> None:
    """Real pseudo-speakers: the source speaker's motion with other manners (amplitude per
    region, width, asymmetry, smoothing) and the same speech, for the style path
    (docs/corpus.md)."""
    from stylespeaker.model.corpus.pseudo_speakers import PseudoRanges, corpus_pseudo_speakers

    with _progress(quiet, "building pseudo-speakers") as cb:
        out = corpus_pseudo_speakers(source, outdir, speakers=speakers,
                                     train_per_speaker=train_per_speaker,
                                     val_per_speaker=val_per_speaker, seed=seed,
                                     ranges=PseudoRanges(rest=tuple(rest_range)),
                                     keep_rest=keep_rest, force=force,
                                     progress=_stage_progress(cb))
    if not quiet:
        typer.echo(f"wrote {out}")


@corpus_app.command("views", epilog="Example:\n\n  stylespeaker corpus views data/synth "
                    "--per-speaker 10 --workers 2\n\n  then train with "
                    '{"reference_views": "reference_views"} in the config')
@cli_errors
def corpus_views_cmd(
    data_dir: Annotated[Path, typer.Argument(help="A corpus in the face model's topology "
                                             "(e.g. from `corpus synth`).")],
    per_speaker: Annotated[int, typer.Option("--per-speaker", help="Training sequences per "
                                             "speaker to view (0 = all).")] = 10,
    workers: Annotated[int, typer.Option("--workers", help="Processes.")] = 1,
    seed: Annotated[int, typer.Option("--seed", help="Seed of the rendered scenes.")] = 0,
    quiet: Quiet = False,
    force: Force = False,
) -> None:
    """Front-end views: render training sequences as talking-face videos and reconstruct
    them, into DATA_DIR/reference_views/ (style references that look like the front end's
    output, for TrainConfig.reference_views)."""
    from stylespeaker.model.corpus.views import build_reference_views

    if per_speaker < 0 or workers < 1:
        raise InputError("--per-speaker/--workers", "must be >= 0 / >= 1")
    with _progress(quiet, "rendering and reconstructing") as cb:
        out = build_reference_views(data_dir, per_speaker=per_speaker, workers=workers,
                                    seed=seed, force=force, progress=_stage_progress(cb))
    if not quiet:
        typer.echo(f"wrote {out}")


def main() -> None:
    """Console-script entry point."""
    app()


if __name__ == "__main__":
    main()

"""``el3dd visualize``: argument parsing for the Rerun viewer of episodes, chains and predictions."""

from __future__ import annotations

from pathlib import Path

import typer

from el3dd_cli.ui import console, fail, progress_bar, run_stage


def _parse_frames(frames: str | None) -> tuple[int, int] | None:
    if frames is None:
        return None
    try:
        a, b = frames.split(":")
        return int(a), int(b)
    except ValueError:
        fail(f"--frames must look like a:b (half-open, e.g. 0:50), got {frames!r}")


def visualize(
    source: Path = typer.Argument(..., help="An el3dd episode h5, a recorded evaluation chain h5, or a CALVIN split folder."),
    episode: int = typer.Option(None, "--episode", help="With a CALVIN split folder: the annotated segment to show."),
    policy: Path = typer.Option(None, "--policy", help="A trained policy: log its plan and every denoising step per frame."),
    save: Path = typer.Option(None, "--save", help="Write an .rrd file (headless) instead of opening a viewer."),
    spawn: bool = typer.Option(False, "--spawn", help="Open the Rerun viewer and stream to it (the default without --save)."),
    frames: str = typer.Option(None, "--frames", help="a:b, the half-open frame range to log."),
    point_stride: int = typer.Option(4, "--point-stride", help="Keep every n-th pixel per axis in the point cloud; 1 = full."),
    full_resolution: bool = typer.Option(False, "--full-resolution", help="Same as --point-stride 1."),
    predict_every: int = typer.Option(1, "--predict-every", help="With --policy: predict at every n-th frame."),
) -> None:
    """Show an episode in Rerun: cameras, fused point cloud, gripper, trajectories, state, denoising."""
    from el3dd_core.visualization.rerun_log import VisualizeConfig, visualize as run_visualize
    from el3dd_core.visualization.sources import SourceError, open_episode

    if save is not None and spawn:
        fail("--save and --spawn exclude each other: write a file, or stream to a viewer")
    try:
        cfg = VisualizeConfig(frames=_parse_frames(frames), point_stride=1 if full_resolution else point_stride,
                              predict_every=predict_every)
        ep = open_episode(source, episode)
        if cfg.frames is not None and not (0 <= cfg.frames[0] < cfg.frames[1] <= ep.num_frames):
            fail(f"{source}: frames {cfg.frames[0]}:{cfg.frames[1]} are outside the episode's 0:{ep.num_frames}")
        loaded = None
        if policy is not None:
            from el3dd_core.evaluation.agents import AgentError, resolve_policy_path
            from el3dd_core.policy.inference import Policy
            from el3dd_core.policy.modeling import CheckpointError

            try:
                loaded = Policy.from_pretrained(resolve_policy_path(policy))
            except (AgentError, CheckpointError) as e:
                fail(str(e))
    except (SourceError, ValueError) as e:
        fail(str(e))
    if save is not None and save.suffix != ".rrd":
        fail(f"{save}: --save writes a Rerun recording; give it the .rrd suffix")
    with progress_bar() as progress:
        a, b = cfg.frames or (0, ep.num_frames)
        bar = progress.add_task("visualize", total=b - a, info=ep.kind)
        stats = run_stage(progress, lambda: run_visualize(ep, cfg, save, loaded, on_frame=lambda _: progress.advance(bar)),
                          (ValueError,), "nothing (the .rrd is written only at the end)", save or source)
    where = f"-> {save} ({stats['bytes'] / 1e6:.1f} MB, {stats['bytes_per_frame'] / 1e3:.0f} kB/frame)" if save else "-> viewer"
    console.print(f"logged {stats['frames']} frames, {stats['points']} points, {stats['predictions']} predictions {where}")

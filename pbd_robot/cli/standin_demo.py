"""``demo``: the operator's whole workflow on the stand-in cell (calibrate, teach, plan, dry
run, replay, report), :mod:`pbd_robot.standin_demo`."""

from __future__ import annotations


def register(commands, groups) -> None:
    p = commands.add_parser("demo", help="the whole workflow on the synthetic cell: calibrate, teach, plan, dry run, "
                                         "replay, report")
    p.add_argument("--out", default="pbd_demo_out", help="output folder (default pbd_demo_out/)")
    p.add_argument("--replay", choices=("controller", "sim"), default="controller",
                   help="controller: through the UR controller stand-in and ur_rtde (default); sim: SimRobot")
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--overwrite", action="store_true", help="write into a non-empty folder that is not a previous demo's")
    p.set_defaults(run=_demo)


def _demo(args) -> int:
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from ..standin_demo import DemoSettings, run_demo

    console = Console(stderr=True)
    tasks = {}
    with Progress(TextColumn("{task.description:<28}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                  TimeElapsedColumn(), console=console) as bar:
        def progress(stage: str, done: int, total: int) -> None:
            if stage not in tasks:
                tasks[stage] = bar.add_task(stage, total=total)
            bar.update(tasks[stage], completed=done, total=total)

        result = run_demo(args.out, DemoSettings(seed=args.seed, replay=args.replay), overwrite=args.overwrite,
                          progress=progress, on_message=lambda t: console.print(t))
    f = result.fidelity
    print("stage times: " + ", ".join(f"{k} {v:.1f} s" for k, v in result.stage_s.items()))
    print(f"replayed on {result.figures['replay']['on']}")
    print(f"fidelity (executed vs drawn tool-tip path, robot base frame): RMS {f.rms_m * 1e3:.3f} mm, "
          f"max {f.max_m * 1e3:.3f} mm; holes within {f.holes_m.max() * 1e3:.3f} mm")
    print(f"total {result.total_s:.1f} s")
    print(f"report: {result.report}")
    return 0

"""``cmr synth``: write a synthetic annotated collection of birds, aeroplanes or cars (see :mod:`cmr_cli.synth`)."""

from __future__ import annotations

from pathlib import Path

import typer


def synth(
    out: Path = typer.Argument(..., help="Output folder (created; must be empty unless --force)."),
    n_train: int = typer.Option(1000, "--n-train", help="Number of training images."),
    n_test: int = typer.Option(200, "--n-test", help="Number of test images."),
    image_size: int = typer.Option(256, "--image-size", help="Longer image side in pixels (64..2048)."),
    seed: int = typer.Option(0, "--seed", help="Random seed; the same seed gives the same collection "
                                               "(identical images, annotations, ground truth)."),
    workers: int = typer.Option(2, "--workers", help="Worker processes (the output does not depend on it)."),
    fmt: str = typer.Option("jpg", "--format", help="Image format: jpg or png."),
    force: bool = typer.Option(False, "--force", help="Overwrite a non-empty output folder."),
    category: str = typer.Option("bird", "--category", help="bird (the 15 CUB keypoints), aeroplane (8) or car "
                                                            "(12; PASCAL3D+ keypoints, seen from all around)."),
):
    """Write an annotated synthetic collection (CUB layout) with 3D ground truth: birds by default."""
    from ..synth import check_args, generate
    from ..ui import console, plural, progress

    cat = check_args(out, n_train, n_test, image_size, workers, force, fmt, seed, category)   # before the bar
    total = n_train + n_test
    with progress() as bar:
        task = bar.add_task("synth", total=total, info="")

        def on_image(split: str, index: int) -> None:
            bar.update(task, advance=1, info=f"{split} {index}")

        summary = generate(out, n_train, n_test, image_size=image_size, seed=seed, workers=workers,
                           force=force, fmt=fmt, on_image=on_image, category=cat.name)
    rate = total / max(summary.seconds, 1e-9)
    console.print(f"wrote {summary.counts['train']} train + {summary.counts['test']} test {cat.noun} images "
                  f"({image_size} px, seed {seed}) to {summary.out} in {summary.seconds:.1f} s "
                  f"({rate:.1f} images/s, {plural(workers, 'worker')})", highlight=False)
    console.print(f"  {summary.mean_visible:.1f} visible keypoints per image on average, "
                  f"{plural(summary.truncated, cat.noun)} cut by the border", highlight=False)
    console.print(f"  annotations: {summary.out / 'train.mat'}, {summary.out / 'test.mat'}; "
                  f"ground truth: {summary.out / 'gt'}; look at {summary.out / 'preview.png'}",
                  highlight=False)


def register(app: typer.Typer) -> None:
    app.command("synth")(synth)

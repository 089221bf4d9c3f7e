"""``cmr check``: validate an annotated image collection before training on it.

Registering the command imports nothing heavy (every ``cmr`` start registers every
command): the data layer (scipy's ``.mat`` reader), numpy and rich's tables are imported
in the command's body.
"""

from __future__ import annotations

from pathlib import Path

import typer

from ..errors import CmrError

DEFAULT_MIN_VISIBLE = 4
"""``--min-visible``'s default: :data:`cmr_cli.data.validate.DEFAULT_MIN_VISIBLE` (a test
checks they agree), repeated here so that registering the command does not import the
data layer."""
RELEASE_MIN_VISIBLE = 7
""":data:`cmr_cli.data.validate.RELEASE_MIN_VISIBLE`, for the help text (likewise)."""


def register(app: typer.Typer) -> None:
    @app.command("check")
    def check(
        annotations: Path = typer.Argument(..., help="CUB-layout annotation file (.mat, struct array 'images')."),
        images: Path = typer.Option(..., "--images", help="Folder the images' rel_path is relative to."),
        category: str | None = typer.Option(
            None, "--category",
            help="cub | aeroplane | car | SPEC.json (default: the category.json beside the file, else "
                 "cub when the file has 15 keypoints)."),
        skip_bad: bool = typer.Option(False, "--skip-bad",
                                      help="Check every image and report all the bad ones instead of "
                                           "stopping at the first (it does not ignore them: the exit status "
                                           "is still 1 when any image is bad)."),
        min_visible: int = typer.Option(DEFAULT_MIN_VISIBLE, "--min-visible", min=0,
                                        help=f"Least visible keypoints of a good image, as `cmr train` "
                                             f"requires (the release dropped CUB images with fewer than "
                                             f"{RELEASE_MIN_VISIBLE}). `cmr sfm --min-visible` is 3: three "
                                             f"keypoints fix a camera, so an image with 3 gets one but is "
                                             f"not trained on."),
    ):
        """Check annotations against their images: files, decoding, keypoints, bboxes, masks.

        The exit status is 0 only when every image is good.
        """
        result = run_check(annotations, images, category, skip_bad, min_visible)
        if result.bad:  # --skip-bad lists them all; a script must still see the failure
            raise CmrError(f"{result.num_bad} of {result.num_images} images are bad (listed above)", annotations)
        return 0


def mask_hint(missing: int, total: int, annotations: Path, images: Path) -> str:
    """The line that says how many images have no mask (`cmr train` needs one per image)
    and the `cmr masks` command that makes them."""
    from shlex import quote

    out = Path(annotations).with_name(f"{Path(annotations).stem}_masks.mat")
    if total == 1:
        some = "the image has no mask"
    elif missing == total:
        some = f"none of the {total} images has a mask"
    else:
        some = f"{missing} of {total} images have no mask"
    them = "it" if missing == 1 else "them"
    return (f"{some} (`cmr train` needs one per image, or --allow-missing-masks): make {them} with "
            f"`cmr masks {quote(str(annotations))} --images {quote(str(images))} -o {quote(str(out))}`")


def run_check(annotations: Path, images: Path, category: str | None, skip_bad: bool, min_visible: int):
    """Validate and print the summary; raises CmrError (exit 1) on the first problem
    without ``skip_bad``, or when no image is usable. With ``skip_bad`` every bad image is
    listed and the caller exits 1 when there is any (:attr:`ValidationResult.bad`)."""
    import numpy as np
    from rich.table import Table

    from ..data.validate import REASONS, validate_file
    from ..ui import console, err_console, progress, styled

    if not Path(images).is_dir():
        raise CmrError("no such images folder (--images)", images)
    from ..data.category import beside_note, choose_category

    choice = choose_category(category, annotations)
    category = choice.category
    if beside_note(choice):
        console.print(beside_note(choice), highlight=False, soft_wrap=True)
    if err_console.is_terminal:
        with progress() as bar:
            task = bar.add_task("checking", total=None, info="")
            records, result = validate_file(annotations, images, category, with_masks=False, skip_bad=skip_bad,
                                            min_visible=min_visible,
                                            progress=lambda k: bar.advance(task, k))
    else:
        records, result = validate_file(annotations, images, category, with_masks=False, skip_bad=skip_bad,
                                        min_visible=min_visible)
    spec = result.category

    t = Table(title=f"cmr check: {annotations}", title_justify="left")
    t.add_column("", style="bold")
    t.add_column("value", justify="right")
    t.add_row("category", f"{spec.name} ({spec.source}, {spec.num_keypoints} keypoints)")
    t.add_row("images", str(result.num_images))
    t.add_row("good", styled((str(result.num_good), "green")))
    t.add_row("bad", styled((str(result.num_bad), "red")) if result.num_bad else "0")
    for r, n in result.counts().items():
        t.add_row(f"  {REASONS[r]}", str(n))
    no_mask = [i for i, r in enumerate(records) if r is not None and r.mask_shape is None]
    t.add_row("without a mask", styled((str(len(no_mask)), "yellow")) if no_mask else "0")
    good = np.asarray(result.good, dtype=np.int64)
    if good.size:
        nv = result.num_visible[good]
        t.add_row("visible keypoints / image",
                  f"min {nv.min()}  median {np.median(nv):g}  mean {nv.mean():.2f}  max {nv.max()}")
        wh = result.sizes[good]
        t.add_row("image sizes (W x H)",
                  f"{wh[:, 0].min()}-{wh[:, 0].max()} x {wh[:, 1].min()}-{wh[:, 1].max()}")
    console.print(t)
    if good.size:
        kt = Table(title="keypoints visible in good images", title_justify="left")
        kt.add_column("keypoint")
        kt.add_column("visible", justify="right")
        kt.add_column("%", justify="right")
        for name, c in zip(spec.keypoints, result.visible_per_keypoint.tolist()):
            kt.add_row(name, str(c), f"{100.0 * c / good.size:.1f}")
        console.print(kt)
    for b in result.bad:  # every one: --skip-bad promises the full list
        console.print(styled(("bad", "yellow"), f" {b.message}"), soft_wrap=True)
    console.print(result.summary(), highlight=False)
    if no_mask:
        console.print(mask_hint(len(no_mask), result.num_images, annotations, images), highlight=False,
                      soft_wrap=True)
    if not good.size:
        raise CmrError(f"no usable images: {result.summary()}", annotations)
    return result

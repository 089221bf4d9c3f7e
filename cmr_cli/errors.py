"""The toolkit's user-facing error type.

Every problem caused by the user's input (a missing file, a corrupt ``.mat``, an image
that cannot be decoded, ...) is raised as :class:`CmrError`. The CLI prints it as one
line and exits with status 1; ``--debug`` shows the traceback as well.
"""

from __future__ import annotations

import os


class CmrError(Exception):
    """A clear, one-line error about the user's input.

    Args:
        message: what is wrong, in plain words.
        path: the file concerned, if any.
        index: the 0-based image index (item) in that file, if any.
        name: an item name (for example the image's ``rel_path``), if any.
    """

    def __init__(self, message: str, path: str | os.PathLike | None = None,
                 index: int | None = None, name: str | None = None):
        self.message = message
        self.path = None if path is None else str(path)
        self.index = index
        self.name = name
        super().__init__(str(self))

    def __str__(self) -> str:
        parts = []
        if self.path is not None:
            parts.append(self.path)
        if self.index is not None:
            item = f"image {self.index}"
            if self.name:
                item += f" ({self.name})"
            parts.append(item)
        elif self.name:
            parts.append(self.name)
        parts.append(self.message)
        return ": ".join(parts)


class DataError(CmrError):
    """A problem with one image or annotation; ``--skip-bad`` may skip these."""

"""Optional dependencies (pyproject's extras): a one-line error naming the extra to install.

Imports nothing from bpp3d, so any layer may use it.
"""

from __future__ import annotations

from contextlib import contextmanager

EXTRAS = {  # top-level module -> the extra that installs it
    "torch": "torch",
    "pybullet": "physics",
    "tensorboard": "train",
    "ray": "ray",
    "fastapi": "app",
    "uvicorn": "app",
    "plotly": "app",
    "stable_baselines3": "sb3",
    "sb3_contrib": "sb3",
}


class MissingExtra(ImportError):
    """An optional dependency is not installed; the message names the extra."""


def missing_extra(e: ImportError, what: str, extra: str | None = None) -> MissingExtra | None:
    """The :class:`MissingExtra` for ``e`` when it is a missing optional module, else None."""
    if isinstance(e, MissingExtra):
        return e
    top = (e.name or "").split(".")[0]
    if top not in EXTRAS:
        return None
    return MissingExtra(f"{what} needs {top}, which is not installed: "
                        f"pip install 'bpp3d[{extra or EXTRAS[top]}]'", name=top)


@contextmanager
def requires(what: str, extra: str | None = None):
    """Turn a missing optional module imported in the block into :class:`MissingExtra`."""
    try:
        yield
    except ImportError as e:
        m = missing_extra(e, what, extra)
        if m is None:
            raise
        raise m from None

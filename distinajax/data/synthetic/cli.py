"""`distinajax.data.synthetic.main` and `camera_from_args`, kept where the package's API
names them: the command line itself is distinajax.commands.synthetic, the camera options'
parsing distinajax.data.synthetic.camera."""

from __future__ import annotations

from collections.abc import Sequence

from distinajax.data.synthetic.camera import camera_from_args

__all__ = ["camera_from_args", "main"]


def main(argv: Sequence[str] | None = None) -> int:
    """`python -m distinajax.data.synthetic` (distinajax.commands.synthetic.main). The top
    layer is imported when called, not when this package loads."""
    from distinajax.commands.synthetic import main as run

    return run(argv)

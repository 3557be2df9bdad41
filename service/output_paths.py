"""Output files of the command line: checked before the work that fills them, not after.

A study or a tuning run can take minutes (a VO study, a quarter of an hour); a typo in
``--out`` must not cost that work, so every command that writes files prepares the location
first and reports a bad one as a one-line error.
"""

from __future__ import annotations

import tempfile
from pathlib import Path


def prepare_output(path: Path, *, directory: bool = False) -> Path:
    """Create the directory that will hold ``path`` (``path`` itself if ``directory``) and
    check that it is writable; raise ``ValueError`` naming the problem otherwise."""
    path = Path(path)
    target = path if directory else path.parent
    if not directory and path.is_dir():
        raise ValueError(f"{path} is a directory; give a file name")
    if target.exists() and not target.is_dir():
        raise ValueError(f"{target} exists and is not a directory")
    try:
        target.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ValueError(f"cannot create {target}: {exc.strerror or exc}") from None
    # Create a file there: permission bits alone say nothing for root or on special file
    # systems (/proc, read-only mounts).
    try:
        with tempfile.NamedTemporaryFile(dir=target, prefix=".apetune-probe-"):
            pass
    except OSError as exc:
        raise ValueError(f"cannot write to {target}: {exc.strerror or exc}") from None
    return path

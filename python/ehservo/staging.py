"""Outputs written whole or not at all: a staging directory inside the output directory, moved into place
only when every file of it is complete (the CLI's commands and ``ehservo.identification`` write this way)."""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from pathlib import Path


@contextlib.contextmanager
def staged(out_dir: Path):
    """Yields (staging, written): a staging directory inside out_dir, whose files move into out_dir only if the
    block completes, and the list that then holds the moved files. A failure leaves out_dir as it was."""
    out_dir.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=".ehservo-staging-", dir=out_dir))
    written: list[Path] = []
    try:
        yield staging, written
        for f in sorted(staging.iterdir()):
            target = out_dir / f.name
            os.replace(f, target)
            written.append(target)
    finally:
        shutil.rmtree(staging, ignore_errors=True)

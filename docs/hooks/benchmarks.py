"""MkDocs hook: publish benchmarks/RESULTS.md and the figures it shows from where they live, without a copy in docs/.

The record of measurements stays one file, ``benchmarks/RESULTS.md``; the site serves it as the page
``benchmarks/RESULTS.md`` and each PNG it shows (``![...](figures/...)``, ``![...](results/...)``) at the same path
under ``benchmarks/``, so its relative image links resolve and ``mkdocs build --strict`` checks them. Other pages may
show those PNGs too (``../benchmarks/figures/...``). A PNG it names that does not exist stays unpublished, and the
strict build then fails on the broken link.
"""

from __future__ import annotations

import re
from pathlib import Path

from mkdocs.config.defaults import MkDocsConfig
from mkdocs.structure.files import File, Files

BENCHMARKS = "benchmarks"
RECORD = "RESULTS.md"
IMAGE = re.compile(r"!\[[^\]]*\]\(([^)\s]+\.png)\)")


def on_files(files: Files, config: MkDocsConfig) -> Files:
    root = Path(config.config_file_path).parent / BENCHMARKS
    record = root / RECORD
    files.append(File.generated(config, f"{BENCHMARKS}/{RECORD}", abs_src_path=str(record)))
    for relative in sorted(set(IMAGE.findall(record.read_text(encoding="utf-8")))):
        image = (root / relative).resolve()
        if image.is_file() and image.is_relative_to(root.resolve()):
            uri = f"{BENCHMARKS}/{image.relative_to(root.resolve()).as_posix()}"
            files.append(File.generated(config, uri, abs_src_path=str(image)))
    return files

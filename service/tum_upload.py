"""A zipped TUM RGB-D sequence as a request body: unpacked with limits, imported to a tour file.

Entries must be relative paths inside the archive (no ``..``, no absolute paths, no links); the
unpacked size and the entry count are bounded before anything is written; the sequence folder is
the one holding ``rgb.txt``.
"""

from __future__ import annotations

import shutil
import stat
import tempfile
import zipfile
from pathlib import Path, PurePosixPath

from storage.exceptions import InvalidTour
from storage.tum import TumOptions, TumSummary, import_tum

__all__ = ["ZIP_TYPES", "import_zip"]

ZIP_TYPES = ("application/zip", "application/x-zip-compressed")
MAX_ENTRIES = 200_000


def _safe_members(zf: zipfile.ZipFile, max_bytes: int) -> list[zipfile.ZipInfo]:
    infos = zf.infolist()
    if len(infos) > MAX_ENTRIES:
        raise InvalidTour(f"the archive has {len(infos)} entries; at most {MAX_ENTRIES}")
    total = 0
    for info in infos:
        p = PurePosixPath(info.filename)
        if p.is_absolute() or ".." in p.parts or "\\" in info.filename:
            raise InvalidTour(f"archive entry {info.filename!r} points outside the archive")
        if stat.S_ISLNK(info.external_attr >> 16):
            raise InvalidTour(f"archive entry {info.filename!r} is a link")
        total += info.file_size
        if total > max_bytes:
            raise InvalidTour(f"the archive unpacks to more than {max_bytes} bytes")
    return infos


def import_zip(archive: Path, out: Path, opts: TumOptions, max_bytes: int) -> TumSummary:
    """Unpack ``archive`` (a zipped TUM sequence) and import it to the tour file ``out``."""
    try:
        zf = zipfile.ZipFile(archive)
    except zipfile.BadZipFile as e:
        raise InvalidTour(f"not a zip archive: {e}") from None
    with zf, tempfile.TemporaryDirectory(prefix="emqa-tum-", dir=out.parent) as tmp:
        members = _safe_members(zf, max_bytes)
        try:
            zf.extractall(tmp, members)
        except (zipfile.BadZipFile, OSError, EOFError) as e:
            raise InvalidTour(f"the archive does not unpack: {e}") from None
        found = sorted(Path(tmp).rglob("rgb.txt"), key=lambda p: len(p.parts))
        if not found:
            raise InvalidTour("the archive holds no rgb.txt: not a TUM RGB-D sequence")
        try:
            summary = import_tum(found[0].parent, out, opts)
        except (ValueError, FileNotFoundError) as e:
            raise InvalidTour(f"TUM import: {e}") from None
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    if not summary.kept:
        raise InvalidTour(f"TUM import kept no frame ({summary.frames_read} read: "
                          f"{summary.dropped_association} without depth within the time limit, "
                          f"{summary.dropped_pose} without a pose, {summary.dropped_blur} "
                          "blurry)")  # fmt: skip
    return summary

"""The patrol archive: every target's result per patrol, and one index table across all patrols.

Layout under the archive root::

    index.csv                                   one row per target per patrol (pandas)
    patrols/<patrol_id>/patrol.json             mission, site, planned targets, start/finish, status
    patrols/<patrol_id>/targets/<target_id>/    one entry per target:
        target.png current.png aligned.png valid.png change_mask.png   (uint8 RGB / 0-255 masks)
        flow.npy (H×W×2 float32)  change_score.npy (H×W float16)  keyflow.csv (N×4)
        e_kpa.json (history)  poses.json (4×4 world->camera matrices)  meta.json (written last)
    patrols/<patrol_id>/reanalyses/<name>/      a reanalysis with other settings (``rephoto.reanalyse``):
        an archive of its own in this layout, holding that one patrol; the patrol's entries stay as flown

Writes are atomic: a target entry is written into a hidden temporary folder beside its final place,
every file is fsynced, and the folder is renamed into place in one step; JSON and the index are
written to a temporary file and ``os.replace``d. A patrol killed halfway therefore leaves only whole
entries; a half-written one stays a ``.tmp-*`` folder that readers ignore and ``cleanup`` removes.
A reanalysis is written the same way, whole: every entry into a hidden folder, then one rename, so an
earlier reanalysis of that name stays until the new one is complete.
If a kill lands between the rename and the index update, ``index()`` repairs the table from the
entries on disk, so nothing archived is lost. Many processes may write to one archive: an entry is
written, renamed and indexed under the archive's lock (``locks.exclusive_lock``, which the kernel
drops when its holder dies), so a temporary folder that ``cleanup`` finds under that lock was left
by a writer that died, never by another patrol's write in flight.
"""

from rephoto.archive.entry import STATUSES, TargetRecord, read_entry, write_entry
from rephoto.archive.store import INDEX_COLUMNS, Archive
from rephoto.errors import ArchiveWriteError

__all__ = ["INDEX_COLUMNS", "STATUSES", "Archive", "ArchiveWriteError", "TargetRecord", "read_entry", "write_entry"]

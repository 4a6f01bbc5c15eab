"""Stage records, content keys, content hashes and the output folder's lock (as in Make / Bazel / DVC).

A stage declares what it reads (files, hashed by content, under labels that do not depend on where the folders
lie) and which upstream stages' outputs it takes. Its key is sha256 of (stage name, its settings as canonical JSON,
the content hash of every file it reads, the digests of its upstream stages' outputs). Its record in
FOLDER/manifest.json lists its outputs with their content hashes, relative to the run folder or the scene. A stage
is skipped only when the record holds the same key and every recorded output still has its hash; otherwise it is
rebuilt (told which outputs changed, so a training can set a replaced checkpoint aside). A rebuilt stage whose
outputs come out the same leaves its dependents alone; one whose outputs differ reruns exactly what reads them.
"""

from __future__ import annotations

import errno
import fcntl
import hashlib
import json
import os
import socket
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, Iterable, Iterator, List, Mapping, Optional, Tuple

from reliable_depth.decode import to_plain
from reliable_depth.io import HASHES as _HASHES
from reliable_depth.io import DataError, file_hash, read_json, relative, write_json

Log = Callable[[str], None]
HASH_CACHE = ".hash_cache.json"
"""Per output folder: sha256 of files by (path, size, mtime, ctime, inode), so unchanged files are not read again."""


def canonical(obj: Any) -> str:
    return json.dumps(to_plain(obj), sort_keys=True, separators=(",", ":"), default=str)


def digest(obj: Any) -> str:
    return hashlib.sha256(canonical(obj).encode()).hexdigest()


def files_below(paths: Iterable[Path]) -> List[Path]:
    """The files of `paths`, folders expanded to every file below them (hidden temporary files excluded)."""
    out: List[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            out += sorted(f for f in p.rglob("*") if f.is_file() and not f.name.startswith("."))
        else:
            out.append(p)
    return out


def labelled(root: Path, files: Iterable[Path], prefix: str = "") -> Dict[str, Path]:
    """{prefix + path relative to root: path}: input labels that stay the same when the folders move."""
    root = Path(root)
    return {prefix + relative(f, root): Path(f) for f in files_below(files)}


@dataclass
class Records:
    """FOLDER/manifest.json: the record of every stage run with FOLDER as its output folder.

    `writable` False: a folder another job owns (a sweep's shared baseline); its stages must be current."""

    folder: Path
    writable: bool = True
    data: Dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.folder = Path(self.folder)
        self.path = self.folder / "manifest.json"
        self.data = read_json(self.path) if self.path.exists() else {"stages": {}}
        if not isinstance(self.data, dict) or not isinstance(self.data.get("stages"), dict):
            raise DataError(f"{self.path}: not a stage manifest (expected an object with 'stages'); remove it")
        cache = self.folder / HASH_CACHE
        try:
            for where, entry in read_json(cache).items():
                if isinstance(entry, list) and len(entry) == 5:  # an older cache's (size, mtime, sha): not trusted
                    _HASHES.setdefault(where, tuple(entry))
        except (DataError, ValueError, TypeError, AttributeError):
            pass  # no cache or an unreadable one: files are hashed again

    def get(self, stage: str) -> Optional[Dict]:
        record = self.data["stages"].get(stage)
        if isinstance(record, dict) and "fingerprint" in record:
            return None  # a record of the former, fingerprint-keyed manifest: the stage runs again
        fields = {"key": str, "files": dict, "outputs": dict, "digest": str, "seconds": (int, float)}
        if record is not None and not (
            isinstance(record, dict) and all(isinstance(record.get(k), t) for k, t in fields.items())
        ):
            raise DataError(f"{self.path}: stages.{stage} is not a stage record of this version; remove it to rerun")
        return record

    def put(self, stage: str, record: Dict) -> None:
        self.data["stages"][stage] = record
        write_json(self.path, self.data)
        write_json(self.folder / HASH_CACHE, {k: list(v) for k, v in _HASHES.items()})


@dataclass
class Roots:
    """The folders recorded output paths are relative to: the stage's output folder ("run:") and the scene."""

    run: Path
    scene: Path

    def label(self, path: Path) -> str:
        """run:REL or scene:REL. Spelled paths are tried before resolved ones: a folder of the scene that is a
        symbolic link to elsewhere (priors/ on another disk) still labels its files as the scene's."""
        for resolve in (False, True):
            full = Path(path).resolve() if resolve else Path(os.path.abspath(path))
            for name in ("run", "scene"):
                root = Path(getattr(self, name))
                try:
                    return f"{name}:{full.relative_to(root.resolve() if resolve else os.path.abspath(root))}"
                except ValueError:
                    continue
        raise DataError(f"{path}: an output outside the run folder ({self.run}) and the scene ({self.scene})")

    def path(self, label: str) -> Path:
        name, rel = label.split(":", 1)
        return Path(getattr(self, name)) / rel


@dataclass
class Job:
    """What a stage's build function is told: its key, the recorded outputs that changed (empty: a first or a
    changed-input run), the stage's previous record (None: a first run; what its outputs were made from, e.g. the
    hash of every file read) and, for a stage whose outputs are shared between run folders (`run_stage`'s `share`),
    the record of this key found current in the shared folder (its outputs are there: take them instead of
    building)."""

    key: str
    stale: List[Path]
    previous: Optional[Dict] = None
    found: Optional[Dict] = None
    basis: Optional[Dict] = None
    """What the key is the digest of (`key_basis`): a side file that names the key carries it (`checked_key`)."""


def key_basis(kind: str, settings: Any, inputs: Mapping[str, str], upstream: Mapping[str, str]) -> Dict:
    """What a stage's key is the sha256 of: its kind, its settings (plain), the content hash of every file it reads
    (by label) and its upstream stages' digests."""
    return {"stage": kind, "settings": settings, "reads": dict(inputs), "upstream": dict(upstream)}


def stage_key(basis: Dict) -> str:
    """A stage's key (of `key_basis`). The one derivation: the key of a run folder's record, of a shared folder's
    record (`share`) and the one a training folder's train_key.json names (`checked_key`) are all this."""
    return digest(basis)


def checked_key(claim: Any) -> Optional[str]:
    """The key a side file's claim ({"key", "basis"}, written from a Job) names, if its basis derives it; a claim
    without a basis (written before claims carried one) names its key as it stands; None: not a claim of a key."""
    if not isinstance(claim, dict) or not isinstance(claim.get("key"), str):
        return None
    if "basis" in claim and (not isinstance(claim["basis"], dict) or stage_key(claim["basis"]) != claim["key"]):
        return None
    return claim["key"]


def changed_outputs(record: Dict, roots: Roots) -> List[Path]:
    """The recorded output files of `record` that are missing or no longer have their recorded hash: a record holds
    its outputs only while this is empty."""
    stale = []
    for label, sha in record["files"].items():
        path = roots.path(label)
        if not path.is_file() or file_hash(path) != sha:
            stale.append(path)
    return stale


def recorded_below(record: Optional[Dict], roots: Roots, folder: Path) -> Dict[str, str]:
    """{path relative to `folder`: sha256} of the recorded output files of `record` that lie below `folder` (the
    place a training's checkpoint has in its model folder, wherever that folder was moved since)."""
    out: Dict[str, str] = {}
    for label, sha in (record or {}).get("files", {}).items():
        try:
            out[str(roots.path(label).resolve().relative_to(Path(folder).resolve()))] = sha
        except ValueError:
            continue
    return out


def holds(folder: Path, files: Mapping[str, str]) -> bool:
    """`folder` holds every file of `files` ({relative path: sha256}, from `recorded_below`) with its hash."""
    return bool(files) and all(
        (Path(folder) / rel).is_file() and file_hash(Path(folder) / rel) == sha for rel, sha in files.items()
    )


def run_stage(
    records: Records,
    roots: Roots,
    stage: str,
    build: Callable[[Job], Tuple[Dict, List[Path]]],
    settings: Any = None,
    reads: Optional[Mapping[str, Path]] = None,
    upstream: Iterable[Dict] = (),
    log: Log = print,
    kind: Optional[str] = None,
    share: Optional[Callable[[str], Path]] = None,
) -> Dict:
    """Run `build` unless `records` holds this stage with the same key and unchanged outputs; returns its output
    values with "stage", "key", "digest" and "at" (the records' folder) added; downstream stages pass it as
    upstream.

    `build(job)` returns (values, output paths: files or folders, inside the run folder or the scene). `kind`
    (default: the stage's name) is what the key names: stages of one kind with the same settings and inputs (a
    sweep baseline's masks and its jobs' mask stage) have one key, so they find each other's outputs.

    `share(key)`: the folder of the scene where this key's outputs lie for every run folder that builds them (a mask
    folder, named by the key). Its own manifest holds the stage's record under `kind` (put there when the stage is
    built, or found current here without it: an older folder); a run folder without a current record of its own is
    told of that record when it is current (`Job.found`), so parallel jobs of a sweep and separate runs of one
    setting take the outputs through the graph, not through a side file of the folder.
    """
    settings = to_plain(settings)  # once: the key and the record take the same plain copy
    inputs = {label: file_hash(p) for label, p in sorted((reads or {}).items())}
    up = {u["stage"]: u["digest"] for u in upstream}
    basis = key_basis(kind or stage, settings, inputs, up)
    key = stage_key(basis)
    record = records.get(stage)
    stale: List[Path] = []
    if record is None:
        why = "first run"
    elif record["key"] != key:
        why = _what_changed(record, settings, inputs, up)
    else:
        stale = changed_outputs(record, roots)
        if not stale:
            log(f"[skip] {stage}: done ({record['seconds']:.1f} s, key {key[:12]})")
            if share is not None and records.writable:
                _share(Path(share(key)), kind or stage, record, roots, found=False)
            return {**record["outputs"], "stage": stage, "key": key, "digest": record["digest"], "at": records.folder}
        why = f"outputs changed: {roots.label(stale[0])}" + (f" and {len(stale) - 1} more" if len(stale) > 1 else "")
    if not records.writable:
        raise DataError(
            f"{records.path}: stage {stage} of this shared folder is not current ({why}); rerun the job that owns "
            f"{records.folder}"
        )
    log(f"[run ] {stage} ({why})")
    found = None
    if share is not None and not stale:  # changed outputs of its own are the shared folder's too: built again
        found = _shared_record(Path(share(key)), kind or stage, key, roots)
    made = _built(build, Job(key, stale, record, found, basis), stage, why, roots)
    new = {"key": key, "settings": settings, "reads": inputs, "upstream": up, **made}
    records.put(stage, new)
    if share is not None:
        _share(
            Path(share(key)), kind or stage, new, roots, found=found is not None and found["digest"] == new["digest"]
        )
    log(f"[done] {stage} in {new['seconds']:.1f} s")
    return {**new["outputs"], "stage": stage, "key": key, "digest": new["digest"], "at": records.folder}


def _built(build: Callable[[Job], Tuple[Dict, List[Path]]], job: Job, stage: str, why: str, roots: Roots) -> Dict:
    """Run `build` (a folder it must write but cannot is one line naming the file) and record what it made: its
    output values, the hashes of its files, their digest and the seconds it took."""
    t = time.perf_counter()
    try:
        values, paths = build(job)
    except OSError as err:
        if err.errno not in READ_ONLY:
            raise
        raise DataError(
            f"{err.filename}: stage {stage} must run ({why}) but cannot write here ({err.strerror})"
        ) from None
    seconds = time.perf_counter() - t
    files = {roots.label(f): file_hash(f) for f in files_below(paths)}
    return {
        "outputs": values,
        "files": files,
        "digest": digest({"outputs": values, "files": files}),
        "seconds": seconds,
    }


def _shared_record(folder: Path, kind: str, key: str, roots: Roots) -> Optional[Dict]:
    """The record of `kind` in a shared output folder's manifest when it has `key` and its outputs are unchanged."""
    try:
        record = Records(folder, writable=False).get(kind) if (folder / "manifest.json").is_file() else None
    except DataError:
        return None  # a damaged shared record: the stage builds and writes it again
    if record is None or record["key"] != key or changed_outputs(record, roots):
        return None
    return record


def _share(folder: Path, kind: str, record: Dict, roots: Roots, found: bool) -> None:
    """Put `record` into the shared output folder's manifest (unless it is there already, `found`, or current): its
    files must be the scene's (another run folder resolves them against its own run folder)."""
    if found or not folder.is_dir() or _shared_record(folder, kind, record["key"], roots) is not None:
        return
    if not all(label.startswith("scene:") for label in record["files"]):
        raise DataError(f"{folder}: a shared output folder's record names files outside the scene")
    try:
        Records(folder).put(kind, record)
    except OSError as err:
        if err.errno not in READ_ONLY:
            raise  # a read-only scene: the shared record is not written (its run folders' own records hold it)


def output(record: Dict, name: str) -> Path:
    """A path output of a stage (stored relative to the folder whose manifest holds the stage)."""
    return Path(record["at"]) / record[name]


def _what_changed(record: Dict, settings: Any, inputs: Dict[str, str], up: Dict[str, str]) -> str:
    if canonical(record.get("settings")) != canonical(settings):
        return "settings changed"
    old = record.get("reads", {})
    changed = sorted(k for k in set(old) | set(inputs) if old.get(k) != inputs.get(k))
    if changed:
        return f"inputs changed: {changed[0]}" + (f" and {len(changed) - 1} more" if len(changed) > 1 else "")
    old_up = record.get("upstream", {})
    names = sorted(k for k in set(old_up) | set(up) if old_up.get(k) != up.get(k))
    return f"upstream changed: {', '.join(names)}" if names else "settings or inputs changed"


# ---------------------------------------------------------------------------------------------------------------
# The lock of an output folder

_HELD: Dict[str, str] = {}
"""Folders this process holds (resolved path -> "shared" / "exclusive"): a folder below an exclusively held one is
covered by that lock."""
LOCK_FILE = ".lock"
READ_ONLY = (errno.EROFS, errno.EACCES, errno.EPERM)


def _covered(folder: Path) -> bool:
    return any(_HELD.get(str(p)) == "exclusive" for p in (folder, *folder.parents))


def _open_lock(path: Path) -> Optional[int]:
    try:
        return os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as err:
        if err.errno not in READ_ONLY:
            raise
        return None


@contextmanager
def locked(folder: Path, shared: bool = False, wait: bool = False) -> Iterator[None]:
    """Hold FOLDER/.lock while the block runs: exclusive for the process that writes the folder, shared for jobs that
    only read it (a sweep's baseline). A folder held by another process is a DataError naming the holder (`wait`:
    block until it is free instead)."""
    folder = Path(folder).resolve()
    if _covered(folder):
        yield
        return
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / LOCK_FILE
    fd = _open_lock(path)
    if fd is None:  # a read-only folder (a shared dataset mount): no process can write it, so none needs the lock
        yield
        return
    try:
        mode = fcntl.LOCK_SH if shared else fcntl.LOCK_EX
        try:
            fcntl.flock(fd, mode if wait else mode | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = path.read_text().strip() or "another process"
            raise DataError(f"{folder}: in use by {holder}; wait for it to finish or use another --output") from None
        if not shared:
            os.ftruncate(fd, 0)
            os.write(fd, f"pid {os.getpid()} on {socket.gethostname()} since {time.strftime('%H:%M:%S')}".encode())
        _HELD[str(folder)] = "shared" if shared else "exclusive"
        try:
            yield
        finally:
            _HELD.pop(str(folder), None)
            fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)

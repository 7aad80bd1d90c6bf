"""The shared noise table: ε for every perturbation α = θ_u + σε (paper §3.2, Algorithm 2).

Workers never send ε itself. They send its offset into a table of standard normal float32 values
that every process of a run holds identically, and ε = table[offset : offset + d] (d = number of
policy parameters); the learner rebuilds ε from the same table to form λ = σε + θ_{u_i} − θ_u.
Offsets are drawn uniformly from every valid offset, [0, size − d].

Contents depend only on ``(seed, size)``. The table is generated in chunks of
:data:`CHUNK_SIZE` entries, chunk ``k`` drawn from
``np.random.Generator(np.random.PCG64(np.random.SeedSequence([seed, k])))`` with
``standard_normal(dtype=np.float32)``, the last chunk truncated. Chunks are independent, so they are
generated in parallel (numpy releases the GIL while filling), and a prefix of the table never
depends on its total size. PCG64's stream is fixed across platforms, but NumPy does not promise
that ``Generator.standard_normal``'s algorithm never changes between releases (NEP 19), so
:meth:`NoiseTable.digest` fingerprints the contents for comparing hosts with different numpy builds.

Size. ES (Salimans et al. 2017) used 250M float32 (1 GB) per host. The default here is
``2**26`` float32 = 256 MiB: all worker processes on a host map one copy (a file in ``/dev/shm``,
shared through the page cache), so the cost is per host, not per process, and it builds in under a
second on two cores. With d up to ~10^6 parameters, 2**26 − 10^6 ≈ 6.6·10^7 distinct offsets remain.
Slices with nearby offsets overlap, which is harmless: offsets are drawn independently, an
overlapping slice is a shifted copy whose entries land in other coordinates (E[ε_i·ε_j] = 0 for
i ≠ j), and an exact repeat among N = 40 draws has probability ~1e-5 per batch.
"""

from __future__ import annotations

import hashlib
import logging
import mmap
import os
import tempfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from dfd.protocol.errors import INT64_MAX, ProtocolError, require_int

__all__ = [
    "CHUNK_SIZE",
    "DEFAULT_TABLE_SEED",
    "DEFAULT_TABLE_SIZE",
    "MAX_TABLE_SIZE",
    "NOISE_DIR_ENV",
    "NoiseTable",
    "generate_noise",
]

log = logging.getLogger(__name__)

DEFAULT_TABLE_SEED = 123
DEFAULT_TABLE_SIZE = 2**26
"""float32 entries: 256 MiB per host."""
CHUNK_SIZE = 2**20
"""Entries per independently seeded chunk. Part of the table's definition: never change it."""
MAX_TABLE_SIZE = 2**32
"""Largest table accepted (16 GiB)."""
NOISE_DIR_ENV = "DFD_NOISE_DIR"
"""Environment variable naming the directory for shared tables (default /dev/shm)."""

_DTYPE = np.dtype("<f4")  # the file format: little-endian float32, no header
_SHM_DIR = Path("/dev/shm")


def _check_seed_size(seed: int, size: int) -> tuple[int, int]:
    seed = require_int(seed, "noise table seed", 0, INT64_MAX)
    size = require_int(size, "noise table size", 1, MAX_TABLE_SIZE)
    return seed, size


def _default_threads() -> int:
    try:
        n = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        n = os.cpu_count() or 1
    return max(1, min(n, 8))


def _fill_chunk(seed: int, k: int, out: np.ndarray) -> None:
    gen = np.random.Generator(np.random.PCG64(np.random.SeedSequence([seed, k])))
    gen.standard_normal(dtype=np.float32, out=out)


def generate_noise(seed: int, size: int, *, threads: int | None = None) -> np.ndarray:
    """The table's contents as a new (size,) float32 array, chunks filled by ``threads`` threads."""
    seed, size = _check_seed_size(seed, size)
    out = np.empty(size, dtype=_DTYPE)
    with _pool(threads) as pool:
        _fill(out, seed, 0, pool)
    return out


def _threads(threads: int | None) -> int:
    return _default_threads() if threads is None else require_int(threads, "threads", 1, 1024)


def _pool(threads: int | None) -> ThreadPoolExecutor:
    return ThreadPoolExecutor(max_workers=_threads(threads))


def _fill(out: np.ndarray, seed: int, first_chunk: int, pool: ThreadPoolExecutor) -> None:
    """Fill ``out`` with chunks ``first_chunk, first_chunk + 1, ...`` (the last one truncated)."""
    n_chunks = -(-len(out) // CHUNK_SIZE)

    def one(i: int) -> None:
        _fill_chunk(seed, first_chunk + i, out[i * CHUNK_SIZE : (i + 1) * CHUNK_SIZE])

    list(pool.map(one, range(n_chunks)))


def _write_table(path: Path, seed: int, size: int, threads: int | None) -> None:
    """Generate the table into a temp file next to ``path``, then atomically rename it."""
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        n_threads = _threads(threads)
        with os.fdopen(fd, "wb") as f, _pool(n_threads) as pool:
            # A bounded buffer of a few chunks per thread, written in order: the file is never
            # mapped writable, so a full tmpfs gives ENOSPC here rather than SIGBUS later.
            group = 4 * n_threads
            buf = np.empty(min(size, group * CHUNK_SIZE), dtype=_DTYPE)
            for start in range(0, size, group * CHUNK_SIZE):
                n = min(size - start, len(buf))
                _fill(buf[:n], seed, start // CHUNK_SIZE, pool)
                f.write(memoryview(buf[:n]).cast("B"))
            f.flush()
            os.fchmod(f.fileno(), 0o644)  # other users' workers on the host may map it too
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def _map_if_valid(path: Path, size: int) -> np.ndarray | None:
    """Map ``path`` read-only if it exists with exactly ``size`` float32 entries."""
    try:
        with open(path, "rb") as f:
            if os.fstat(f.fileno()).st_size != size * _DTYPE.itemsize:
                return None
            mm = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
    except (FileNotFoundError, NotADirectoryError):
        return None
    return np.frombuffer(mm, dtype=_DTYPE)  # the array keeps the mapping alive


def _candidate_dirs(directory: str | os.PathLike[str] | None) -> list[Path]:
    if directory is not None:
        return [Path(directory)]
    env = os.environ.get(NOISE_DIR_ENV)
    if env:
        return [Path(env)]
    return [_SHM_DIR, Path.home() / ".cache" / "dfd"]


def _has_room(directory: Path, nbytes: int, create: bool) -> bool:
    try:
        if create:
            directory.mkdir(parents=True, exist_ok=True)
        if not directory.is_dir() or not os.access(directory, os.W_OK | os.X_OK):
            return False
        st = os.statvfs(directory)
    except OSError:
        return False
    return st.f_bavail * st.f_frsize >= nbytes


class NoiseTable:
    """A read-only float32 noise table of ``size`` entries generated from ``seed``.

    Build one with :meth:`shared` (one copy per host, memory-mapped) or :meth:`in_memory`.
    """

    __slots__ = ("_data", "path", "seed", "size")

    def __init__(self, seed: int, size: int, data: np.ndarray, path: Path | None = None) -> None:
        if data.shape != (size,) or data.dtype != _DTYPE or data.flags.writeable:
            raise ValueError("NoiseTable needs a read-only (size,) float32 array")
        self.seed = seed
        self.size = size
        self.path = path
        self._data = data

    @classmethod
    def in_memory(
        cls,
        seed: int = DEFAULT_TABLE_SEED,
        size: int = DEFAULT_TABLE_SIZE,
        *,
        threads: int | None = None,
    ) -> NoiseTable:
        """A private copy, same contents as the shared table of the same ``(seed, size)``."""
        data = generate_noise(seed, size, threads=threads)
        data.flags.writeable = False
        return cls(int(seed), int(size), data)

    @classmethod
    def shared(
        cls,
        seed: int = DEFAULT_TABLE_SEED,
        size: int = DEFAULT_TABLE_SIZE,
        directory: str | os.PathLike[str] | None = None,
        *,
        threads: int | None = None,
    ) -> NoiseTable:
        """The host's copy: ``dfd-noise-<seed>-<size>.f32`` mapped read-only.

        The directory is ``directory``, else ``$DFD_NOISE_DIR``, else ``/dev/shm``, falling back to
        ``~/.cache/dfd`` when /dev/shm is missing, not writable or too full. An existing file of
        exactly ``4 * size`` bytes is used as is; otherwise the table is generated into a temp
        file in the same directory and renamed into place, so processes that start together may
        all generate it, and all end up mapping one complete file.
        """
        seed, size = _check_seed_size(seed, size)
        name = f"dfd-noise-{seed}-{size}.f32"
        nbytes = size * _DTYPE.itemsize
        dirs = _candidate_dirs(directory)
        for d in dirs:
            data = _map_if_valid(d / name, size)
            if data is not None:
                return cls(seed, size, data, d / name)
        for d in dirs:
            # Create the directory unless it is /dev/shm, whose absence means "no shm here".
            if not _has_room(d, nbytes, create=d != _SHM_DIR):
                continue
            path = d / name
            log.info("generating noise table seed=%d size=%d at %s", seed, size, path)
            _write_table(path, seed, size, threads)
            data = _map_if_valid(path, size)
            if data is None:
                raise OSError(f"noise table {path} changed size while it was being mapped")
            return cls(seed, size, data, path)
        where = ", ".join(str(d) for d in dirs)
        raise OSError(
            f"no writable directory with {nbytes} bytes free for the noise table (tried {where}); "
            f"set {NOISE_DIR_ENV} to a directory with room"
        )

    @property
    def data(self) -> np.ndarray:
        """The whole table, read-only (size,) float32."""
        return self._data

    def valid_offset(self, offset: Any, dim: Any) -> bool:
        """True if ``table[offset : offset + dim]`` is a full slice of ``dim >= 1`` entries."""
        try:
            offset = require_int(offset, "offset")
            dim = require_int(dim, "dim")
        except ProtocolError:
            return False
        return dim >= 1 and 0 <= offset <= self.size - dim

    def get(self, offset: int, dim: int) -> np.ndarray:
        """ε = table[offset : offset + dim] as a read-only float32 view (no copy)."""
        dim = require_int(dim, "noise slice length", 1, self.size)
        offset = require_int(offset, "noise offset", 0, self.size - dim)
        return self._data[offset : offset + dim]

    def sample_offset(self, rng: np.random.Generator, dim: int) -> int:
        """An offset drawn uniformly from [0, size − dim]."""
        dim = require_int(dim, "noise slice length", 1, self.size)
        return int(rng.integers(0, self.size - dim, endpoint=True))

    def digest(self) -> str:
        """BLAKE2b-128 of the contents, hex; equal on every host that built the same table."""
        return hashlib.blake2b(memoryview(self._data).cast("B"), digest_size=16).hexdigest()

    def __repr__(self) -> str:
        where = self.path if self.path is not None else "in memory"
        return f"NoiseTable(seed={self.seed}, size={self.size}, {where})"

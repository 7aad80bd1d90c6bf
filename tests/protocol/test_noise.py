"""Noise table: contents defined by (seed, size) alone, one shared copy per host, valid slices."""

from __future__ import annotations

import multiprocessing as mp
import os
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dfd.protocol.errors import ProtocolError
from dfd.protocol.noise import (
    CHUNK_SIZE,
    NOISE_DIR_ENV,
    NoiseTable,
    generate_noise,
)

SIZE = 2**21 + 12345  # three chunks, the last one truncated


def _reference(seed: int, size: int) -> np.ndarray:
    """The documented definition, written out chunk by chunk in one thread."""
    parts = []
    for k in range(-(-size // CHUNK_SIZE)):
        gen = np.random.Generator(np.random.PCG64(np.random.SeedSequence([seed, k])))
        parts.append(gen.standard_normal(CHUNK_SIZE, dtype=np.float32))
    return np.concatenate(parts)[:size]


@pytest.fixture(scope="module")
def table() -> NoiseTable:
    return NoiseTable.in_memory(7, SIZE)


def test_contents_match_the_chunked_definition(table: NoiseTable) -> None:
    assert np.array_equal(table.data, _reference(7, SIZE))
    assert table.data.dtype == np.float32 and table.data.shape == (SIZE,)


def test_thread_count_does_not_change_contents(table: NoiseTable) -> None:
    assert np.array_equal(generate_noise(7, SIZE, threads=1), table.data)
    assert np.array_equal(generate_noise(7, SIZE, threads=3), table.data)


def test_contents_look_standard_normal(table: NoiseTable) -> None:
    x = table.data.astype(np.float64)
    # 2.1M samples: mean and variance within ~6 standard errors.
    assert abs(x.mean()) < 6 / np.sqrt(SIZE)
    assert abs(x.var() - 1.0) < 6 * np.sqrt(2 / SIZE)
    # Chunks are not copies of each other and different seeds give different tables.
    assert not np.array_equal(x[:1000], x[CHUNK_SIZE : CHUNK_SIZE + 1000])
    assert not np.array_equal(generate_noise(8, 1000), table.data[:1000])


def test_prefix_is_independent_of_total_size(table: NoiseTable) -> None:
    for size in (1, 1000, CHUNK_SIZE, CHUNK_SIZE + 1, 2 * CHUNK_SIZE + 5):
        assert np.array_equal(generate_noise(7, size), table.data[:size])


def test_shared_equals_in_memory_and_across_directories(tmp_path: Path, table: NoiseTable) -> None:
    a = NoiseTable.shared(7, SIZE, tmp_path / "a")
    b = NoiseTable.shared(7, SIZE, tmp_path / "b")
    assert a.path == tmp_path / "a" / f"dfd-noise-7-{SIZE}.f32"
    assert a.path.stat().st_size == 4 * SIZE
    assert a.path.read_bytes() == b.path.read_bytes() == table.data.tobytes()
    for offset, dim in [(0, 1), (123, 5958), (SIZE - 5958, 5958), (CHUNK_SIZE - 3, 10)]:
        assert a.get(offset, dim).tobytes() == table.get(offset, dim).tobytes()
        assert b.get(offset, dim).tobytes() == table.get(offset, dim).tobytes()
    assert a.digest() == b.digest() == table.digest()
    assert NoiseTable.in_memory(7, SIZE - 1).digest() != table.digest()
    # No temp files are left behind.
    assert sorted(p.name for p in (tmp_path / "a").iterdir()) == [a.path.name]


def test_shared_reuses_an_existing_file(tmp_path: Path) -> None:
    first = NoiseTable.shared(3, 5000, tmp_path)
    inode = first.path.stat().st_ino
    again = NoiseTable.shared(3, 5000, tmp_path)
    assert again.path.stat().st_ino == inode
    assert np.array_equal(again.data, first.data)


def test_shared_regenerates_a_wrong_size_file(tmp_path: Path) -> None:
    path = tmp_path / "dfd-noise-3-5000.f32"
    path.write_bytes(b"\x00" * (4 * 5000 - 4))
    t = NoiseTable.shared(3, 5000, tmp_path)
    assert t.path == path and path.stat().st_size == 4 * 5000
    assert np.array_equal(t.data, generate_noise(3, 5000))


def test_shared_tables_are_read_only(tmp_path: Path, table: NoiseTable) -> None:
    s = NoiseTable.shared(3, 5000, tmp_path)
    for t in (s, table):
        eps = t.get(10, 20)
        assert not eps.flags.writeable and not t.data.flags.writeable
        with pytest.raises(ValueError):
            eps[0] = 1.0
    # A view, not a copy.
    assert np.shares_memory(s.get(10, 20), s.data)


def test_directory_from_environment(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(NOISE_DIR_ENV, str(tmp_path / "env"))
    t = NoiseTable.shared(4, 3000)
    assert t.path == tmp_path / "env" / "dfd-noise-4-3000.f32"


def test_falls_back_to_cache_dir_without_shm(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import dfd.protocol.noise as noise

    monkeypatch.delenv(NOISE_DIR_ENV, raising=False)
    monkeypatch.setattr(noise, "_SHM_DIR", tmp_path / "no-such-shm")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    t = NoiseTable.shared(4, 3000)
    assert t.path == tmp_path / "home" / ".cache" / "dfd" / "dfd-noise-4-3000.f32"
    assert not (tmp_path / "no-such-shm").exists()


def test_unwritable_directory_is_a_clear_error(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    with pytest.raises(OSError, match="DFD_NOISE_DIR"):
        NoiseTable.shared(4, 3000, blocker)


def _create_shared(args: tuple[str, int, int]) -> bytes:
    directory, seed, size = args
    t = NoiseTable.shared(seed, size, directory, threads=1)
    return t.get(0, size).tobytes()


def test_concurrent_creators_both_succeed_and_agree(tmp_path: Path) -> None:
    size = 2**22
    ctx = mp.get_context("spawn")
    with ctx.Pool(2) as pool:
        a, b = pool.map(_create_shared, [(str(tmp_path), 11, size)] * 2)
    assert a == b == generate_noise(11, size).tobytes()
    assert os.listdir(tmp_path) == [f"dfd-noise-11-{size}.f32"]


def test_get_rejects_invalid_slices(table: NoiseTable) -> None:
    for offset, dim in [(-1, 5), (SIZE - 4, 5), (SIZE, 1), (0, 0), (0, SIZE + 1), (1.0, 5)]:
        assert not table.valid_offset(offset, dim)
        with pytest.raises(ProtocolError):
            table.get(offset, dim)
    assert not table.valid_offset(True, 5) and not table.valid_offset("3", 5)
    assert table.valid_offset(0, SIZE) and table.valid_offset(np.int64(SIZE - 5), 5)
    assert table.get(SIZE - 5, 5).shape == (5,)


@pytest.mark.parametrize(("seed", "size"), [(-1, 10), (0, 0), (0, 2**40), (1.5, 10), (True, 10)])
def test_bad_seed_or_size_rejected(seed: object, size: object) -> None:
    with pytest.raises(ProtocolError):
        NoiseTable.in_memory(seed, size)  # type: ignore[arg-type]


@settings(max_examples=300, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(1, SIZE))
def test_sampled_offsets_are_valid(table: NoiseTable, rng_seed: int, dim: int) -> None:
    rng = np.random.default_rng(rng_seed)
    for _ in range(5):
        offset = table.sample_offset(rng, dim)
        assert type(offset) is int and 0 <= offset <= SIZE - dim
        assert table.valid_offset(offset, dim) and table.get(offset, dim).shape == (dim,)


def test_sampled_offsets_cover_every_valid_offset_uniformly() -> None:
    t = NoiseTable.in_memory(1, 50)
    dim, n = 41, 20000  # ten valid offsets, 0..9
    rng = np.random.default_rng(6)
    counts = np.bincount([t.sample_offset(rng, dim) for _ in range(n)], minlength=10)
    assert counts.shape == (10,) and counts.sum() == n
    # Each count is Binomial(n, 0.1): sd ~ 42; allow 6 sd.
    assert np.all(np.abs(counts - n / 10) < 6 * np.sqrt(n * 0.1 * 0.9))
    with pytest.raises(ProtocolError):
        t.sample_offset(np.random.default_rng(0), 51)
    with pytest.raises(ProtocolError):
        t.sample_offset(np.random.default_rng(0), 0)


def test_contents_pinned_across_hosts_and_numpy_releases() -> None:
    """A test vector, not a result of this code: the table is a cross-host contract.

    Learner and workers on different machines (and numpy builds) must hold the same table. If
    numpy ever changes ``standard_normal``'s algorithm, this fails here rather than as silently
    wrong gradients in a mixed-version cluster. Recorded with numpy 2.4 on x86-64.
    """
    t = NoiseTable.in_memory(123, 2**20 + 7)
    assert t.digest() == "b58979d6b34fee2479cf819d26963d8d"
    assert t.data[:3].tolist() == [-0.03328682482242584, 1.1667463779449463, -0.5064895153045654]

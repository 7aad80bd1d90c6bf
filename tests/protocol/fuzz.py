"""Byte-level mutations of valid encodings, shared by the decoders' property tests."""

from __future__ import annotations

from hypothesis import strategies as st


def mutate(draw: st.DrawFn, data: bytes) -> bytes:
    """One of: flip 1-3 bits, truncate, append 1-16 random bytes, or overwrite one byte."""
    out = bytearray(data)
    op = draw(st.sampled_from(["flip", "truncate", "extend", "set"]))
    if op == "flip":
        for _ in range(draw(st.integers(1, 3))):
            i = draw(st.integers(0, len(out) - 1))
            out[i] ^= 1 << draw(st.integers(0, 7))
    elif op == "truncate":
        del out[draw(st.integers(0, len(out) - 1)) :]
    elif op == "extend":
        out += draw(st.binary(min_size=1, max_size=16))
    else:
        out[draw(st.integers(0, len(out) - 1))] = draw(st.integers(0, 255))
    return bytes(out)

"""A server's file area read and written in one vectored call (protocol/segment.py).

The client's mapping sees exactly what a piece-by-piece write would have put there, and
reads return each piece's own bytes, whatever the order and gaps of the pieces.
"""

from __future__ import annotations

import numpy as np
import pytest
from parscale.protocol.errors import ParscaleError
from parscale.protocol.segment import ALIGN, MAX_GAP, SEGMENT_DIR, Segment

pytestmark = pytest.mark.skipif(SEGMENT_DIR is None, reason="no /dev/shm")

AREA = 64 * ALIGN


@pytest.fixture
def pair():
    client = Segment.create(AREA, AREA)
    server = Segment.open_file(client.path, AREA, AREA, 1 << 20)
    yield client, server
    server.close()
    client.close()


def pieces(rng, offsets_sizes):
    return [(o, rng.integers(0, 256, size, dtype=np.uint8)) for o, size in offsets_sizes]


@pytest.mark.parametrize(
    "layout",
    [
        [(0, 100), (128, 64), (192, 1), (256, 0), (256, 300)],  # aligned, gaps < ALIGN
        [(0, 10), (10 + MAX_GAP, 5)],  # the largest gap taken in one call
        [(0, 10), (11 + MAX_GAP, 5)],  # a larger one: piece by piece
        [(640, 64), (0, 64)],  # descending: piece by piece
    ],
)
def test_write_many_and_read_many_agree_with_the_mapping(pair, layout):
    client, server = pair
    rng = np.random.default_rng(len(layout))
    before = np.frombuffer(client.reply_area, np.uint8).copy()
    data = pieces(rng, layout)
    server.reply_area.write_many(data)
    seen = np.frombuffer(client.reply_area, np.uint8)
    expected = before.copy()
    for offset, piece in data:
        expected[offset : offset + piece.size] = piece
    written = np.zeros(AREA, bool)
    for offset, piece in data:
        written[offset : offset + piece.size] = True
    # the pieces land where they belong; a gap byte may be zeroed, nothing else changes
    np.testing.assert_array_equal(seen[written], expected[written])
    span = slice(min(o for o, _ in data), max(o + p.size for o, p in data))
    outside = np.ones(AREA, bool)
    outside[span] = False
    np.testing.assert_array_equal(seen[outside], before[outside])
    gaps = ~written
    gaps[outside] = False
    assert np.all((seen[gaps] == 0) | (seen[gaps] == before[gaps]))
    # the request area read back, piece by piece or in one call: the same bytes
    np.frombuffer(client.request_area, np.uint8)[:] = seen
    got = server.request_area.read_many([(o, p.size, f"a{i}") for i, (o, p) in enumerate(data)])
    for (_, piece), back in zip(data, got, strict=True):
        np.testing.assert_array_equal(back, piece)
        assert back.flags.writeable and back.size == piece.size


def test_read_many_past_the_end_of_the_file_names_the_array(pair):
    _, server = pair
    with pytest.raises(ParscaleError) as err:
        server.reply_area.read_many([(0, 64, "ids"), (AREA - 64, 128, "T_fluid")])
    assert err.value.field == "T_fluid"

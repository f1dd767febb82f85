from parscale.server.clients import ClientTable, ReplyCache


def test_reply_cache_answers_only_a_true_retry():
    cache = ReplyCache(per_client=2)
    cache.put(b"a", 1, [b"reply-1"], b"h1")
    assert cache.get(b"a", 1, b"h1") == [b"reply-1"]
    assert cache.get(b"a", 1, b"other request, same id") is None  # e.g. a restarted client
    assert cache.get(b"b", 1, b"h1") is None
    cache.put(b"a", 2, [b"reply-2"], b"h2")
    cache.put(b"a", 3, [b"reply-3"], b"h3")
    assert cache.get(b"a", 1, b"h1") is None  # oldest dropped
    assert cache.hits == 1
    cache.forget(b"a")
    assert cache.get(b"a", 3, b"h3") is None


def test_client_table_expires_silent_clients():
    now = [0.0]
    table = ClientTable(timeout=5.0, clock=lambda: now[0])
    table.seen(b"x")
    now[0] = 3.0
    table.seen(b"y")
    now[0] = 6.0
    assert [r.identity for r in table.expire()] == [b"x"]
    assert len(table) == 1

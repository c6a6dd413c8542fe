import gc
import weakref

from companion.heap import freeze_startup_heap


class _Node:
    """A container the collector tracks (a plain class instance)."""

    other: object = None


def test_that_the_starts_garbage_is_collected_and_what_lives_is_left_out_of_later_collections() -> None:
    garbage = _Node()
    garbage.other = garbage  # a cycle: only the collector frees it
    garbage_ref = weakref.ref(garbage)
    del garbage
    alive = _Node()
    alive.other = alive
    plain = _Node()
    plain_ref = weakref.ref(plain)
    try:
        frozen = freeze_startup_heap()
        assert garbage_ref() is None
        assert frozen == gc.get_freeze_count() > 0
        # no later collection walks what was alive at the freeze ...
        assert not any(o is alive for o in gc.get_objects())
        # ... and what was frozen is still freed when its last reference goes
        del plain
        assert plain_ref() is None
        made_after = _Node()
        assert any(o is made_after for o in gc.get_objects())
    finally:
        gc.unfreeze()
    assert any(o is alive for o in gc.get_objects())

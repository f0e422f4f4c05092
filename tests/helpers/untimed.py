"""Reports without what depends on the machine's state at run time."""

TIMED = ("timing", "seconds", "threads")


def untimed(obj, drop=TIMED):
    """``obj`` without wall times (keys ``timing``, ``seconds``, ``*_s``) and the
    simulator's thread count (chosen from the cores idle when a run starts); ``drop``: the
    keys left out (besides every ``*_s``)."""
    if isinstance(obj, dict):
        return {k: untimed(v, drop) for k, v in obj.items()
                if k not in drop and not k.endswith("_s")}
    if isinstance(obj, list):
        return [untimed(v, drop) for v in obj]
    return obj

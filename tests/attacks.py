"""What an attacker on an open bus puts, and a bus that delivers it as an open Zenoh router does.

A put on a key expression with wildcards (``hsurf/*/vehicle/agent1/cmd``, ``hsurf/sim/**``,
``hsurf/sim/vehicle/ag$*/cmd``) reaches every subscriber whose expression intersects it, and the
subscriber gets the key as the attacker wrote it. :func:`inject` does that on the in-process
bus, with Zenoh's own ``KeyExpr.intersects`` deciding who gets it.
"""

from __future__ import annotations

import zenoh

from common.bus import InProcessBus, Sample


def wildcard_forms(key: str) -> list[str]:
    """``key`` with ``*`` in the fleet, node and last chunk, ``$*`` in the fleet and node chunk,
    and ``**`` after the section and after the fleet."""
    c = key.split("/")
    forms = {"/".join([c[0], "*", *c[2:]]), "/".join([c[0], c[1] + "$*", *c[2:]]),
             "/".join([*c[:-1], "*"]), "/".join([*c[:3], "**"]), "/".join([*c[:2], "**"])}
    if len(c) > 4:
        forms |= {"/".join([*c[:3], "*", *c[4:]]), "/".join([*c[:3], c[3][:2] + "$*", *c[4:]])}
    return sorted(forms - {key})


def inject(bus: InProcessBus, key: str, payload: bytes) -> int:
    """Deliver ``payload`` under ``key`` (any key expression) to every subscription of ``bus``
    that Zenoh would deliver it to; returns how many got it."""
    ke = zenoh.KeyExpr(key)
    n = 0
    for sub in list(bus._subs):  # the test reaches into the bus: it plays the network
        if any(zenoh.KeyExpr(e).intersects(ke) for e in sub.key_exprs):
            sub.push(Sample(key, payload))
            n += 1
    return n

"""Fixtures of the conformance tests (the rig itself is in ``acomms_rig.py``)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from acomms_rig import AcommsRig, acomms_rig, set_config


@pytest.fixture(scope="module", params=["pty", "tcp"])
def rig(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
        ) -> Iterator[AcommsRig]:
    tmp: Path = tmp_path_factory.mktemp(f"acomms-{request.param}")
    with acomms_rig(tmp, request.param) as r:
        # The periodic $CAREV resets acomms' state machine (commstate.got_carev): a host that
        # runs data cycles switches it off, as test_periodic_revision switches it on.
        for mod in r.modems.values():
            assert set_config(mod, "REV", 0) == {"REV", "0"}
        yield r

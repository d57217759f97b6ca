"""The generic object dictionaries: shipped EDS files in step with the code that generates them."""

from __future__ import annotations

import canopen
import pytest

from drivers.canopen_od import DEVICE_TYPE, PROFILES, eds_path, eds_text


@pytest.mark.parametrize("profile", PROFILES)
def test_shipped_eds_matches_the_generator(profile):
    assert eds_path(profile).read_text(encoding="utf-8") == eds_text(profile), (
        f"{eds_path(profile).name} is stale: run python -m drivers.canopen_od")


@pytest.mark.parametrize("profile", PROFILES)
def test_shipped_eds_imports_with_the_objects_the_host_maps(profile):
    od = canopen.import_od(str(eds_path(profile)), 5)
    assert od[0x1000].default == DEVICE_TYPE[profile]
    for index in (0x1017, 0x1018, 0x1800, 0x1A00):
        assert index in od
    if profile == "cia402":
        for index in (0x6040, 0x6041, 0x6060, 0x6064, 0x606C, 0x607A, 0x6081, 0x6083, 0x6084, 0x1400, 0x1600):
            assert index in od
        assert od[0x6064].pdo_mappable
    else:
        assert od[0x6004].pdo_mappable and od[0x6030][1].pdo_mappable

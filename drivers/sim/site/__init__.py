"""The simulated construction site: terrain, machine and markers, rendered survey photos, ground truth.

`Site(load_scenario("paper"))` builds a scenario (``fixtures/scenarios/*.toml``); `Site.render()`
makes its photos (cached on disk), `Site.imu_settings()` and `Site.uav_mission()` feed the simulated
IMU and UAV, `Site.write(dir)` writes photos, ``truth.json`` and the marker layout. The command line
is `slopemap.drivers.sim.site.cli.main` (``slopemap sim``).
"""

from .scenario import Scenario, ScenarioError, load_scenario, loads_scenario, scenario_names
from .site import Gauge, Site, SiteFiles

__all__ = ["Gauge", "Scenario", "ScenarioError", "Site", "SiteFiles", "load_scenario", "loads_scenario",
           "scenario_names", "main"]


def main(argv=None) -> int:
    """``slopemap sim`` (see `cli`)."""
    from .cli import main as _main

    return _main(argv)

"""Named, seeded scenarios: a world, where the robot starts, its stations, who walks by.

* ``room``: Toda experiment 1: a 6.0 x 3.5 m room with furniture, joined to a 2.2 m
  wide corridor by a 0.8 m door; three stations symmetric around the room's centre
  (Açıkel & Gökçen merge three such stations); a person walks in through the door during the
  second station, in front of the camera, and out again.
* ``trees``: Toda experiment 3: a 10 x 6 m garden behind a low fence with three trees
  swaying in about 1 m/s of wind, their low leaves a noisy layer around each trunk.
* ``hall``: a 25 x 20 m (500 m²) hall with a grid of pillars, like Açıkel & Gökçen's mosque.
* ``hall-loop``: the same hall, driven once round two of its pillars (35 m) with a URG on,
  back to the first station: the pose graph closes the loop (the summary counts closures).
* ``yard``: an outdoor area 40 m across with a GPS origin (Açıkel & Gökçen's outdoor claim).

Every scenario gives a sweep pattern sized for the simulator; ``short=True`` gives the
coarse pattern CI runs.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

from robot.sim.world import Slab, Trunk, Walker, Wall, World, box


@dataclass(frozen=True)
class Pattern:
    """Sweep pattern: pan and tilt ranges and steps (degrees), samples per step."""

    pan_from_deg: float = -90.0
    pan_to_deg: float = 90.0
    pan_step_deg: float = 1.0
    tilt_from_deg: float = -10.0
    tilt_to_deg: float = 40.0
    tilt_step_deg: float = 1.0
    samples: int = 10


@dataclass
class Scenario:
    name: str
    world: World
    #: Stations as (x, y) in metres; the robot faces the scene's centre at each.
    stations: list[tuple[float, float]]
    centre: tuple[float, float]
    pattern: Pattern
    short_pattern: Pattern
    #: The person walks when the robot has stood at this station (1-based) for this long.
    walker_station: int | None = None
    walker_delay_s: float = 3.0
    #: GPS: (lat, lon, alt) of the world origin, or None indoors (no fix ever).
    gps_origin: tuple[float, float, float] | None = None
    gps_cold_start_s: float = 8.0
    description: str = ""
    extras: dict[str, float] = field(default_factory=dict)
    #: The robot carries a URG-04LX, mapped live with every scan.
    urg: bool = False

    def station_yaw(self, index: int) -> float:
        """Yaw (radians, counter-clockwise from east) facing the centre from station ``index``."""
        x, y = self.stations[index]
        return math.atan2(self.centre[1] - y, self.centre[0] - x)


def _room(seed: int) -> Scenario:
    h = 2.5
    world = World(seed=seed)
    walls = [
        Wall(0.0, 0.0, 6.0, 0.0, 0, h),
        Wall(6.0, 0.0, 6.0, 3.5, 0, h),
        Wall(0.0, 3.5, 0.0, 0.0, 0, h),
        Wall(0.0, 3.5, 2.6, 3.5, 0, h),  # north wall, west of the door
        Wall(3.4, 3.5, 6.0, 3.5, 0, h),  # north wall, east of the door
        Wall(2.6, 3.5, 3.4, 3.5, 2.0, h),  # lintel over the 0.8 m door
        # the corridor, 2.2 m wide, beyond the door
        Wall(-1.0, 3.5, 0.0, 3.5, 0, h),
        Wall(6.0, 3.5, 7.0, 3.5, 0, h),
        Wall(-1.0, 5.7, 7.0, 5.7, 0, h),
        Wall(-1.0, 3.5, -1.0, 5.7, 0, h),
        Wall(7.0, 3.5, 7.0, 5.7, 0, h),
    ]
    slabs = [Slab(-1.0, 7.0, 0.0, 5.7, 0.0), Slab(-1.0, 7.0, 0.0, 5.7, h)]
    world.add(walls, slabs)
    for x0, y0, x1, y1, height in (
        (0.5, 0.4, 1.3, 1.0, 0.75),
        (4.9, 2.5, 5.5, 3.2, 1.6),
        (4.5, 0.25, 4.9, 0.65, 0.5),
    ):
        w, s = box(x0, y0, x1, y1, height)
        world.add(w, s)
    centre = (3.0, 1.75)
    stations = [
        (centre[0] + 1.1 * math.cos(math.radians(a)), centre[1] + 1.1 * math.sin(math.radians(a)))
        for a in (210, 330, 90)
    ]
    world.walkers.append(
        Walker(
            ((6.5, 4.6), (3.0, 4.6), (3.0, 3.2), (2.3, 1.7), (3.0, 3.2), (3.0, 4.6), (-0.5, 4.6)),
            speed_m_s=1.0,
        )
    )
    return Scenario(
        "room",
        world,
        stations,
        centre,
        Pattern(-90, 90, 2.0, -20, 40, 2.0, 10),
        Pattern(-90, 90, 6.0, -20, 40, 10.0, 5),
        walker_station=2,
        description="6.0 x 3.5 m room, 0.8 m door to a 2.2 m corridor (Toda exp. 1)",
    )


def _trees(seed: int) -> Scenario:
    world = World(seed=seed)
    fence = 0.8
    world.add(
        [
            Wall(0, 0, 10, 0, 0, fence),
            Wall(10, 0, 10, 6, 0, fence),
            Wall(10, 6, 0, 6, 0, fence),
            Wall(0, 6, 0, 0, 0, fence),
        ],
        [Slab(-5, 15, -5, 11, 0.0)],
    )
    for x, y, r, phase in ((2.5, 4.0, 0.15, 0.0), (6.0, 1.8, 0.12, 1.7), (8.0, 4.5, 0.10, 3.1)):
        world.trunks.append(
            Trunk(
                x,
                y,
                r,
                height=5.0,
                sway_amplitude_m=0.25,
                sway_hz=0.4,
                phase=phase,
                wind_deg=20.0,
                canopy_inner_m=r + 0.15,
                canopy_outer_m=r + 0.6,
                canopy_z0=0.0,
                canopy_density_per_m=1.5,
            )
        )
    centre = (5.0, 3.0)
    stations = [
        (centre[0] + 1.6 * math.cos(math.radians(a)), centre[1] + 1.2 * math.sin(math.radians(a)))
        for a in (200, 340, 90)
    ]
    return Scenario(
        "trees",
        world,
        stations,
        centre,
        Pattern(-90, 90, 3.0, -10, 40, 3.0, 10),
        Pattern(-90, 90, 9.0, -10, 30, 10.0, 5),
        gps_origin=(39.8905, 32.7830, 941.0),
        description="10 x 6 m garden, three trees swaying in ~1 m/s wind (Toda exp. 3)",
    )


def _hall(seed: int) -> Scenario:
    world = World(seed=seed)
    w, d, h = 25.0, 20.0, 8.0
    world.add(
        [
            Wall(0, 0, w, 0, 0, h),
            Wall(w, 0, w, d, 0, h),
            Wall(w, d, 0, d, 0, h),
            Wall(0, d, 0, 0, 0, h),
        ],
        [Slab(0, w, 0, d, 0.0), Slab(0, w, 0, d, h)],
    )
    for px in (5.0, 10.0, 15.0, 20.0):
        for py in (5.0, 15.0):
            walls, slabs = box(px - 0.3, py - 0.3, px + 0.3, py + 0.3, h)
            world.add(walls, slabs)
    centre = (12.5, 10.0)
    stations = [
        (centre[0] + 3.0 * math.cos(math.radians(a)), centre[1] + 3.0 * math.sin(math.radians(a)))
        for a in (210, 330, 90)
    ]
    return Scenario(
        "hall",
        world,
        stations,
        centre,
        Pattern(-90, 90, 3.0, -10, 45, 3.0, 10),
        Pattern(-90, 90, 10.0, -10, 45, 15.0, 5),
        description="25 x 20 m hall with pillars (Açıkel & Gökçen's mosque, Fig. 9)",
    )


def _hall_loop(seed: int) -> Scenario:
    hall = _hall(seed)
    # Round the pillars at (5, 5) and (10, 5) and back, 2.2 m clear of every pillar, so a
    # 5.6 m URG sees pillars or a wall on every leg.
    stations = [(2.5, 2.5), (12.5, 2.5), (12.5, 10.0), (2.5, 10.0), (2.5, 2.5)]
    return dataclasses.replace(
        hall,
        name="hall-loop",
        stations=stations,
        # Dense in pan, a few rows near level: what matching one station's cloud to
        # another's needs (the hall's own pattern leaves 10-30 hits within 10 m).
        pattern=Pattern(-90, 90, 2.0, 0, 30, 5.0, 10),
        short_pattern=Pattern(-90, 90, 4.0, 0, 30, 15.0, 3),
        urg=True,
        description="the hall driven once round two pillars (35 m) with a URG, back to the start",
    )


def _yard(seed: int) -> Scenario:
    world = World(seed=seed)
    world.add([], [Slab(-30, 30, -30, 30, 0.0)])
    for x0, y0, x1, y1, height in (
        (8, 8, 14, 12, 3.0),
        (-15, -6, -9, 4, 4.0),
        (-4, 12, 4, 16, 2.5),
        (10, -14, 13, -11, 1.5),
    ):
        walls, slabs = box(x0, y0, x1, y1, height)
        world.add(walls, slabs)
    for x, y in ((-8, 10), (5, -7), (15, 2)):
        world.trunks.append(Trunk(x, y, 0.2, 6.0))
    centre = (0.0, 0.0)
    stations = [
        (3.0 * math.cos(math.radians(a)), 3.0 * math.sin(math.radians(a))) for a in (210, 330, 90)
    ]
    return Scenario(
        "yard",
        world,
        stations,
        centre,
        Pattern(-90, 90, 3.0, -10, 30, 3.0, 10),
        Pattern(-90, 90, 10.0, -10, 30, 10.0, 5),
        gps_origin=(39.8890, 32.7800, 940.0),
        description="outdoor area 40 m across with a GPS origin (Açıkel & Gökçen)",
    )


SCENARIOS = {
    "room": _room, "trees": _trees, "hall": _hall, "hall-loop": _hall_loop, "yard": _yard
}  # fmt: skip


def _region(hall: Scenario, k: int, n: int) -> Scenario:
    """Robot ``k`` of ``n`` in the hall: a strip of its own, 25 / n m wide, crossed south to
    north through three stations; a URG, whose 5.6 m reaches into the neighbours' strips."""
    x = (k + 0.5) * 25.0 / n
    stations = [(x, 3.0), (x, 10.0), (x, 17.0)]
    return dataclasses.replace(hall, name=f"hall@{k}/{n}", stations=stations, urg=True,
                               description=f"the hall, strip {k + 1} of {n}")  # fmt: skip


def scenario(name: str, seed: int = 0) -> Scenario:
    """A named scenario; ``hall@K/N`` is robot K's strip of the hall in a fleet of N."""
    base, _, region = name.partition("@")
    if base == "hall" and region:
        k, _, n = region.partition("/")
        if k.isdigit() and n.isdigit() and 0 <= int(k) < int(n) <= 16:
            return _region(_hall(seed), int(k), int(n))
    try:
        build = SCENARIOS[name]
    except KeyError:
        raise ValueError(
            f"unknown scenario {name!r}; expected one of {', '.join(SCENARIOS)}"
        ) from None
    return build(seed)

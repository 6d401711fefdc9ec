"""The knobs of the synthetic actor generator (:mod:`.objects`): densities a user sets, and the tuning constants.

:class:`ActorConfig` is what a dataset config changes (how busy the street is); :class:`ActorTuning` holds every
constant the generator's placement rules use (spacings, speeds, probabilities, sizes), each with its unit, so
that no rule hides a literal. Both are frozen: a generated dataset is a function of the seed and these values.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["ActorConfig", "ActorTuning"]


@dataclass(frozen=True)
class ActorConfig:
    """Object densities (relative to a busy city street)."""

    traffic: float = 1.0  # vehicles per lane metre multiplier
    parking: float = 0.55  # occupancy of parking lanes
    pedestrians: float = 1.0
    work_zones: float = 0.25  # probability that a parking lane has a work zone
    carpark_occupancy: tuple[float, float] = (0.3, 0.95)
    radius: float = 95.0  # objects within this distance of the ego's route (plus half its length)
    clearance: float = 0.15  # minimum gap between any two objects' footprints, metres


@dataclass(frozen=True)
class ActorTuning:
    """The tuning constants of :func:`generate_actors`: what traffic looks like, as opposed to how much of it.

    :class:`ActorConfig` holds the densities a user changes; these fix speeds, spacings, clearances and
    probabilities. Lengths are metres, along a road (``s``) or across it (``u``) unless noted; speeds are m/s;
    ``(lo, hi)`` pairs are the bounds of a uniform draw. The generated dataset is a function of every value
    here: changing one changes every scene.
    """

    # ------------------------------------------------ unit mixes: (kind, relative frequency)
    # moving platoons; "tow" is a truck towing a trailer
    lane_mix: tuple = (("car", 0.78), ("truck", 0.07), ("bus", 0.04), ("tow", 0.03), ("motorcycle", 0.045),
                       ("construction_vehicle", 0.01), ("bicycle", 0.015))
    # queues at a red stop line (the lane mix without tows, construction vehicles and bicycles)
    queue_mix: tuple = (("car", 0.78), ("truck", 0.07), ("bus", 0.04), ("motorcycle", 0.045))
    # parking lanes
    park_mix: tuple = (("car", 0.8), ("truck", 0.07), ("trailer", 0.015), ("construction_vehicle", 0.015),
                       ("bus", 0.02), ("motorcycle", 0.04), ("bicycle", 0.04))
    # car-park bays
    carpark_mix: tuple = (("car", 0.9), ("truck", 0.06), ("motorcycle", 0.04))
    # ------------------------------------------------ platoons (both road families)
    density_floor: float = 1e-3  # a density of ActorConfig is floored at this before a gap is divided by it
    gap_per_speed: float = 1.5  # mean platoon gap grows by this many metres per m/s of speed (s)
    platoon_gap_min: float = 2.0  # least bumper-to-bumper gap in a moving platoon, m
    moving_speed: float = 0.1  # a platoon slower than this (the ego's at rest) is labelled stopped, m/s
    # ------------------------------------------------ family-0 (green) lanes
    green_speed: tuple[float, float] = (3.0, 13.0)  # platoon speed of a lane other than the ego's, m/s
    green_draw_spacing: float = 6.0  # one candidate unit is drawn per this many lane metres (+ 2), m
    green_gap: float = 10.0  # mean platoon gap at standstill, at traffic density 1, m
    ego_gap: float = 1.5  # least gap in front of and behind the ego in its lane's platoon, m
    # ------------------------------------------------ family-1 (red) lanes
    queue_zone_pad: float = 1.5  # crossing zones of a red lane: the stop-line margin plus this, m
    queue_rate: float = 1.6  # mean vehicles queued at a stop line (Poisson), at traffic density 1
    queue_max: int = 6  # most vehicles in one queue
    queue_reach: float = 30.0  # stop lines up to this far outside the sampled stretch get a queue, m
    queue_stop_gap: float = 0.3  # the first queued vehicle stops this far behind the stop line, m
    queue_length: float = 80.0  # a queue reaches at most this far back from the stop line, m
    queue_gap_min: float = 1.0  # least gap between queued vehicles, m
    queue_gap_mean: float = 1.2  # mean extra gap between queued vehicles (exponential), m
    queue_clear: float = 8.0  # a queued box this close (centre) to another crossing zone is dropped, m
    red_speed: tuple[float, float] = (3.0, 11.0)  # platoon speed of a red lane (clear of crossings), m/s
    red_draw_spacing: float = 8.0  # one candidate unit per this many lane metres (+ 2), m
    red_gap: float = 14.0  # mean platoon gap at standstill, at traffic density 1, m
    # ------------------------------------------------ shoulders: parking lanes
    shoulder_zone_pad: float = 3.0  # crossing zones of a shoulder: the stop-line margin plus this, m
    park_draw_spacing: float = 5.0  # one candidate per this many shoulder metres (+ 2), m
    park_width_slack: float = 0.1  # a parked vehicle may be this much wider than the shoulder, m
    park_gap_min: float = 0.8  # least gap between parked vehicles, m
    park_gap_mean: float = 2.5  # mean extra gap between parked vehicles (exponential), m
    park_yaw_noise: float = 0.02  # sigma of a parked vehicle's heading noise, rad
    park_u_jitter: float = 0.15  # lateral offset, uniform in +-this fraction of the shoulder's free width
    # ------------------------------------------------ shoulders: work zones
    work_zone_length: tuple[float, float] = (14.0, 32.0)  # length of a work zone, m
    work_zone_clear: float = 20.0  # a work zone starts and ends at least this far inside the stretch, m
    work_zone_buffer: float = 3.0  # no crossing zone may come this close to a work zone, m
    work_zone_park_gap: float = 1.5  # parked vehicles keep this far from a work zone, m
    cone_start: float = 1.0  # first cone this far into the work zone, m
    cone_end: float = 0.5  # no cone within this of the work zone's end, m
    cone_spacing: tuple[float, float] = (2.0, 3.5)  # distance between cones (one draw per zone), m
    cone_u: float = 0.35  # cones stand this far outside the lane edge, m
    cone_yaw: float = 3.0  # a cone's heading is uniform in +-this (its shape is symmetric), rad
    barrier_width_margin: float = 0.3  # an end barrier is at most the shoulder width minus this, m
    barrier_u: float = 0.1  # end barriers sit this far outwards of the shoulder's centre line, m
    machine_cv_p: float = 0.7  # probability that a work zone's machine is a construction vehicle (else a truck)
    machine_length_margin: float = 4.0  # the machine is at most the zone length minus this, m
    machine_width_slack: float = 0.2  # the machine may be this much wider than the shoulder, m
    machine_u: float = 0.15  # the machine sits this far outwards of the shoulder's centre line, m
    # ------------------------------------------------ shoulders: bike lanes
    bike_speed: tuple[float, float] = (2.5, 6.0)  # cyclists' speed (one per lane), m/s
    bike_draw_spacing: float = 20.0  # one candidate per this many lane metres (+ 2), m
    rider_height: float = 1.6  # least box height of a bicycle with its rider, m
    bike_gap_min: float = 3.0  # least gap between cyclists, m
    bike_gap_mean: float = 45.0  # mean extra gap between cyclists at pedestrian density 1, m
    # ------------------------------------------------ sidewalks
    sidewalk_min_width: float = 2.0  # narrower sidewalks get no pedestrians, m
    kerb_inset: float = 0.4  # a green road's carriageway, shrunk by this, is where red walkers stop, m
    walk_lane_first: float = 1.0  # first walking lane this far from the kerb, m
    walk_lane_margin: float = 0.45  # no walking lane within this of the sidewalk's outer edge, m
    walk_lane_step: float = 0.95  # distance between walking lanes, m
    walk_speed: tuple[float, float] = (0.9, 1.6)  # walking speed (one per walking lane), m/s
    walk_draw_spacing: float = 5.0  # one candidate walker per this many metres (+ 2), m
    child_p: float = 0.08  # probability that a walker is a child
    child_scale: tuple[float, float, float] = (0.8, 0.8, 0.68)  # a child's box relative to an adult's (dx, dy, dz)
    walk_gap_min: float = 0.8  # least gap between walkers in a lane, m
    walk_gap_mean: float = 40.0  # mean extra gap between walkers at pedestrian density 1, m
    kerb_wait: float = 0.5  # a walker whose walk comes this close to a green carriageway waits instead, m
    stand_spacing: float = 90.0  # one standing pedestrian per this many sidewalk metres (Poisson mean), m
    sitting_p: float = 0.04  # probability that a standing pedestrian sits or lies instead
    sitting_height: float = 0.7  # a sitting pedestrian's height relative to a standing one
    stand_u_inner: float = 0.6  # standing pedestrians keep this far from the kerb, m
    stand_u_outer: float = 0.4  # and this far from the sidewalk's outer edge, m
    kerb_object_spacing: float = 120.0  # one cone or barrier at the kerb per this many metres (Poisson), m
    kerb_cone_p: float = 0.6  # probability that a kerb object is a cone (else a barrier)
    kerb_object_u: float = 0.45  # kerb objects stand this far from the kerb, m
    parked_cycle_spacing: float = 150.0  # one parked bicycle per this many sidewalk metres (Poisson), m
    parked_cycle_height: float = 1.15  # most box height of a parked bicycle (no rider), m
    parked_cycle_u: float = 0.4  # parked bicycles stand this far inside the sidewalk's outer edge, m
    parked_cycle_yaw_noise: float = 0.1  # sigma of their heading noise about square to the road, rad
    # ------------------------------------------------ car parks
    carpark_reach: float = 30.0  # lots up to this much farther than the sampling radius are filled, m
    bay_max_length: float = 4.95  # most length of a vehicle in a bay, m
    bay_max_width: float = 2.3  # most width of a vehicle in a bay, m
    bay_flip_p: float = 0.3  # probability that a vehicle is parked tail-in
    bay_yaw_noise: float = 0.03  # sigma of a parked vehicle's heading noise, rad
    bay_pos_noise: float = 0.1  # sigma of a parked vehicle's position noise (each axis), m
    lot_peds: float = 2.0  # mean pedestrians per lot (Poisson), at pedestrian density 1
    aisle_end_margin: float = 1.0  # lot pedestrians keep this far from the lot's short sides, m
    aisle_spread: float = 1.5  # lateral spread about the aisle's centre line, uniform in +-this, m
    aisle_speed: tuple[float, float] = (0.6, 1.2)  # lot pedestrians' walking speed, m/s
    aisle_walk_p: float = 0.6  # probability that a lot pedestrian walks (if the walk stays in the lot)
    aisle_walk_margin: float = 0.5  # a walk must stay this far inside the lot's short sides, m
    # ------------------------------------------------ appearance variants (see .textures)
    ped_styles: int = 9  # pedestrian variants drawn uniformly from 0 .. ped_styles - 1
    barrier_styles: int = 3  # barrier colour variants (``_appearance`` knows 3)

"""The long-tail suite: pre-crash scenarios of the NHTSA typology as closed-loop synthetic scenes.

`nsjax data convert --source synthetic --suite longtail` writes scenes of
eight families taken from the pre-crash scenario typology of Najm et al.
(2007, DOT HS 810 767), the scenarios behind most police-reported crashes
(docs/long_tail.md has each family with a figure):

  lead_stopped        lead vehicle stopped in the ego lane (half the time revealed by a lead that changes lane)
  lead_braking        lead vehicle braking hard to a stop, close ahead
  cut_in_close        a vehicle of the next lane cutting in close and slower
  ped_behind_parked   pedestrian stepping out from behind a parked van (hidden until it clears the van)
  cyclist_swerve      cyclist on the kerb edge swerving into the lane ahead
  oncoming_drift      oncoming vehicle drifting across the centre line into the ego lane, then back
  junction_red_runner crossing traffic at the junction that runs its red light (the ego has green)
  lane_closed         the ego lane closed by a cone taper (half the time with a stalled vehicle inside)

Each family draws its parameters (distances, speeds, timing, occlusion,
traffic in the other lane) from the ranges of `RANGES`; `LongTailScene`
builds the scene on the synthetic world of `nsjax.data.synthetic_sim` and
drives its ego with that module's expert plus two long-tail skills: it
yields to any object whose constant-velocity course crosses its corridor
when it would be there, and it changes lane around a static blockage when
the other lane is clear. The adversary of each family is scripted and
ignores the ego (a pre-crash scenario is one where the other road user
does not yield); the other traffic drives with IDM. Everything is
deterministic from the rng: suites are drawn per seed, so families tuned
on one seed range are reported on another.
"""

from __future__ import annotations

import math

import numpy as np

from nsjax.data.synthetic_sim import (ARM, BOX, CAR_SIZES, EGO_SIZE, INNER, LANE_WIDTH, OUTER, PED_SIZE, ROAD_HALF,
                                      SPEED_LIMIT, Actor, Path, Scene, _line, lane_path, route)  # fmt: skip

FAMILIES = ("lead_stopped", "lead_braking", "cut_in_close", "ped_behind_parked", "cyclist_swerve", "oncoming_drift",
            "junction_red_runner", "lane_closed")  # fmt: skip
SECONDS = 16.0  # s per scene: 2 s of history, then the event within the next 3-10 s

# Parameter ranges (uniform) per family; "ego_speed" (m/s) is the ego's cruise speed in every family.
RANGES = {
    "lead_stopped": {"ego_speed": (8.0, 13.0), "distance": (45.0, 85.0), "reveal_gap": (18.0, 32.0)},
    "lead_braking": {"ego_speed": (8.0, 13.0), "gap": (12.0, 24.0), "brake_at": (3.0, 6.0), "decel": (4.0, 7.0)},
    "cut_in_close": {
        "ego_speed": (8.0, 13.0),
        "ahead": (3.0, 9.0),
        "slower": (0.0, 3.0),
        "cut_at": (2.5, 5.0),
        "duration": (1.2, 2.5),
    },
    "ped_behind_parked": {
        "ego_speed": (6.0, 10.0),
        "walk_speed": (1.2, 2.2),
        "walk_at": (3.0, 6.0),
        "warning": (1.4, 2.6),
    },
    "cyclist_swerve": {
        "ego_speed": (8.0, 12.0),
        "bike_speed": (3.0, 5.0),
        "behind": (15.0, 30.0),
        "swerve": (1.2, 2.2),
        "duration": (1.0, 2.0),
    },
    "oncoming_drift": {
        "ego_speed": (8.0, 13.0),
        "oncoming_speed": (8.0, 13.0),
        "drift_gap": (35.0, 60.0),
        "drift": (1.7, 2.7),
        "duration": (1.2, 2.2),
        "hold": (1.5, 3.0),
        "meet_at": (5.0, 8.0),
    },
    "junction_red_runner": {
        "ego_speed": (8.0, 12.0),
        "runner_speed": (9.0, 14.0),
        "arrive_at": (5.0, 8.0),
        "offset": (-0.8, 0.8),
    },
    "lane_closed": {"ego_speed": (8.0, 13.0), "distance": (45.0, 85.0), "taper": (12.0, 20.0), "closed": (20.0, 40.0)},
}
OTHER_LANE_TRAFFIC = 0.5  # share of scenes with a faster car in the other lane that delays a lane change
REVEAL_SHARE = 0.5  # lead_stopped: share of scenes where a lead changes lane and reveals the stopped vehicle
STALLED_SHARE = 0.5  # lane_closed: share of closures with a stalled vehicle behind the taper
YIELD_WINDOW = 1.5  # s, the expert yields when it would reach a predicted crossing within this of the object
YIELD_HORIZON = 5.0  # s of constant-velocity prediction of every moving object
VAN = (5.2, 2.0, 2.4)  # (l, w, h) m, the parked van that hides the pedestrian


def draw(rng: np.random.Generator, family: str) -> dict:
    """One variant's parameters: a value from each of the family's ranges."""
    if family not in RANGES:
        raise ValueError(f"unknown long-tail family {family!r}; known: {', '.join(FAMILIES)}")
    return {k: float(rng.uniform(lo, hi)) for k, (lo, hi) in RANGES[family].items()}


class LongTailScene(Scene):
    """A scene of one long-tail family; `params` holds the drawn parameters (recorded with the scene)."""

    # --- set-up -----------------------------------------------------------------
    def _setup(self):
        r, fam = self.rng, self.family
        self.params = draw(r, fam)
        lane = {"oncoming_drift": "inner", "ped_behind_parked": "outer", "cyclist_swerve": "outer"}.get(fam)
        self.lane = lane or str(r.choice(["inner", "outer"]))
        self.route = route("straight", self.lane)
        self.v_cruise = min(self.params["ego_speed"], SPEED_LIMIT)
        v_init = self.v_cruise * r.uniform(0.9, 1.0)
        self.red_until, self.queued, self.lane_change, self.emergency_pending = -1.0, False, None, False
        s0 = float(r.uniform(20.0, 40.0))
        if fam == "junction_red_runner":  # reach the junction at arrive_at, at the cruise speed
            s0 = ARM - BOX - v_init * (self.params["arrive_at"] - 1.0)
        self.ego = Actor("ego", "ego", (*EGO_SIZE, 1.6), path=self.route, s=s0, v=v_init, v0=self.v_cruise)
        self.actors.append(self.ego)
        self.blockers = []  # static objects in the ego lane that the expert may pass by a lane change
        keep_clear = getattr(self, f"_setup_{fam}")(s0, v_init)
        self._background(s0, keep_clear)

    def _background(self, s0, keep_clear):
        """Oncoming traffic (not in the lane of the drifting vehicle) and the kerbside clutter of the world."""
        r = self.rng
        for ln in ("inner", "outer"):
            if self.family == "oncoming_drift" and ln == "inner":
                continue
            for s in np.sort(r.uniform(0, ARM * 2 - 20, size=int(r.integers(1, 3)))):
                self._car(lane_path(2, ln), float(s), r.uniform(6, 12))
        x_reach = -ARM + s0 + self.v_cruise * self.seconds
        self._clutter(
            max(-ARM, -ARM + s0 - 70.0), min(ARM, x_reach + 70.0), cross=x_reach > -70.0, keep_clear=keep_clear
        )

    def _other_lane(self) -> str:
        return "inner" if self.lane == "outer" else "outer"

    def _lane_y(self, lane: str) -> float:
        return INNER if lane == "inner" else OUTER

    def _other_lane_traffic(self, s0, v):
        if self.rng.random() < OTHER_LANE_TRAFFIC:  # faster, from behind: the lane change has to wait for it
            self._car(
                lane_path(0, self._other_lane()), s0 - self.rng.uniform(5.0, 25.0), v + self.rng.uniform(2.0, 4.0)
            )

    def _setup_lead_stopped(self, s0, v):
        p = self.params
        x = -ARM + s0 + p["distance"]
        self.blockers.append(self._static("vehicle.car", CAR_SIZES[0], (x, self._lane_y(self.lane))))
        if self.rng.random() < REVEAL_SHARE:  # a lead at the ego's speed changes lane reveal_gap before it
            lead_s = s0 + self.rng.uniform(15.0, 25.0)
            lead = self._car(lane_path(0, self.lane), lead_s, v, v0=v)
            t_cut = max(0.5, (s0 + p["distance"] - p["reveal_gap"] - lead_s) / max(v, 1.0) - 1.0)
            lead.lane_shift, lead.ignores_ego = (
                (t_cut, 2.0, self._lane_y(self._other_lane()) - self._lane_y(self.lane)),
                True,
            )
        else:
            self._other_lane_traffic(s0, v)
        return [(x - 20.0, x + 10.0)]

    def _setup_lead_braking(self, s0, v):
        p = self.params
        lead = self._car(lane_path(0, self.lane), 0.0, v, v0=v)
        lead.s = s0 + EGO_SIZE[0] / 2 + p["gap"] + lead.size[0] / 2
        lead.brake, lead.ignores_ego = (p["brake_at"], p["decel"], v / p["decel"] + 3.0), True
        self._other_lane_traffic(s0, v)
        return []

    def _setup_cut_in_close(self, s0, v):
        p = self.params
        delta = self._lane_y(self.lane) - self._lane_y(self._other_lane())
        speed = max(2.0, v - p["slower"])
        # where it starts so that at cut_at it is `ahead` m in front of the (constant-speed) ego
        car = self._car(lane_path(0, self._other_lane()), 0.0, speed, v0=speed)
        car.s = s0 + EGO_SIZE[0] / 2 + p["ahead"] + car.size[0] / 2 + (v - speed) * p["cut_at"]
        car.lane_shift, car.ignores_ego = (p["cut_at"], p["duration"], delta), True
        return []

    def _setup_ped_behind_parked(self, s0, v):
        p, walk = self.params, 2 * ROAD_HALF + 2.0
        y_van = -ROAD_HALF - VAN[1] / 2 + 0.3  # parked with its left wheels on the road
        y_seen = y_van + VAN[1] / 2 + PED_SIZE[1] / 2  # out from behind the van's left side: visible from then on
        t_seen = p["walk_at"] + (y_seen - y_van) / p["walk_speed"]
        # the ego's front, at its speed, is `warning` s from the pedestrian's line when it steps out
        x_cross = -ARM + s0 + v * (t_seen + p["warning"]) + EGO_SIZE[0] / 2
        self._static("vehicle.truck", VAN, (x_cross - VAN[0] / 2 - 0.6, y_van))
        self.actors.append(Actor("pedestrian", "human.pedestrian.adult", PED_SIZE, xy=np.array([x_cross, y_van]),
                                 yaw=math.pi / 2, vel=np.array([0.0, p["walk_speed"]]), walk_from=p["walk_at"],
                                 walk_until=p["walk_at"] + walk / p["walk_speed"], appear=t_seen))  # fmt: skip
        return [(x_cross - VAN[0] - 15.0, x_cross + 10.0)]

    def _setup_cyclist_swerve(self, s0, v):
        p = self.params
        edge = self._lane_y(self.lane) - (LANE_WIDTH / 2 + 0.05)  # the ego lane's kerb edge, beside its corridor
        path = Path.from_points(_line((-ARM, edge), (ARM, edge)))
        s = s0 + EGO_SIZE[0] / 2 + p["behind"] + (v - p["bike_speed"]) * 3.0  # the ego `behind` m back at t = 3 s
        bike = Actor("vehicle", "vehicle.bicycle", (1.8, 0.6, 1.7), path=path, s=s, v=p["bike_speed"], v0=p["bike_speed"],
                     ignores_ego=True)  # fmt: skip
        # it swerves when the ego, closing in, is ~4/3 s of its own speed behind
        t_swerve = 3.0 + max(0.0, (p["behind"] - 4.0 * v / 3.0) / max(v - p["bike_speed"], 0.5))
        bike.lane_shift = (t_swerve, p["duration"], p["swerve"])
        self.actors.append(bike)
        return []

    def _setup_oncoming_drift(self, s0, v):
        p = self.params
        vo = p["oncoming_speed"]
        # They meet (front to front) at meet_at if neither brakes; the drift starts at drift_gap m apart.
        x_meet = -ARM + s0 + v * p["meet_at"]
        s_on = (ARM - x_meet) - vo * p["meet_at"]  # the oncoming path runs from x = +ARM westward
        car = self._car(lane_path(2, "inner"), max(0.0, s_on), vo, v0=vo)
        car.category, car.size = "vehicle.car", CAR_SIZES[0]  # a truck's 9 m swing in the drift leaves no swerve room
        t_drift = max(2.5, p["meet_at"] - p["drift_gap"] / (v + vo))
        car.lane_shift = (t_drift, p["duration"], p["drift"], t_drift + p["duration"] + p["hold"])
        car.ignores_ego = True
        return []

    def _setup_junction_red_runner(self, s0, v):
        p, r = self.params, self.rng
        runner_lane = str(r.choice(["inner", "outer"]))
        path = lane_path(1, runner_lane)  # northbound, from the ego's right
        x_c = -self._lane_y(runner_lane)  # its lane's x; the ego's lane is at y = lane_y
        t_ego = (ARM + x_c - s0) / v  # the ego at the conflict point at constant speed
        s_c = ARM + self._lane_y(self.lane)  # the runner's arc length at the ego lane
        runner = self._car(
            path, s_c - p["runner_speed"] * (t_ego + p["offset"]), p["runner_speed"], v0=p["runner_speed"]
        )
        runner.ignores_ego = True
        for ln in ("inner", "outer"):  # the cross road's other side waits at its red light
            queue = lane_path(3, ln, through=False)
            back = 2.0
            for _ in range(int(r.integers(0, 3))):
                car = self._car(queue, 0.0, 0.0, v0=0.0)
                car.s = queue.length - back - car.size[0] / 2
                back += car.size[0] + 2.0
        return []

    def _setup_lane_closed(self, s0, v):
        p, y = self.params, self._lane_y(self.lane)
        x0 = -ARM + s0 + p["distance"]
        side = -1.0 if self.lane == "outer" else 1.0  # the taper starts at the lane's road-edge side
        n_taper = 6
        for k in range(n_taper):  # diagonally across the lane
            u = k / (n_taper - 1)
            cone = self._static(
                "movable_object.trafficcone",
                (0.4, 0.4, 0.8),
                (x0 + u * p["taper"], y + side * (LANE_WIDTH / 2 - 0.3) * (1 - 2 * u)),
            )
            self.blockers.append(cone)
        n_row = int(p["closed"] // 4.0)
        for k in range(1, n_row + 1):  # along the closed lane's far side
            self.blockers.append(
                self._static(
                    "movable_object.trafficcone",
                    (0.4, 0.4, 0.8),
                    (x0 + p["taper"] + 4.0 * k, y - side * (LANE_WIDTH / 2 - 0.3)),
                )
            )
        if self.rng.random() < STALLED_SHARE:
            self.blockers.append(self._static("vehicle.car", CAR_SIZES[0], (x0 + p["taper"] + 6.0, y)))
        self._other_lane_traffic(s0, v)
        return [(x0 - 20.0, x0 + p["taper"] + p["closed"] + 10.0)]

    # --- the expert's long-tail skills ---------------------------------------------
    def _stop_points(self):
        return super()._stop_points() + self._predicted_stops()

    def _predicted_stops(self) -> list[float]:
        """Arc lengths at which to stop short of every moving object whose constant-velocity course enters the
        ego's corridor ahead within YIELD_WINDOW s of when the ego, at its current speed, would get there."""
        ego, stops = self.ego, []
        v_ego = max(ego.v, 2.0)
        taus = np.arange(0.0, YIELD_HORIZON + 1e-9, 0.25)
        for o in self.actors:
            if o is ego or o.clutter or o.kind not in ("vehicle", "pedestrian") or len(o.history) < 2:
                continue
            now, before = o.history[-1], o.history[-2]
            if now is None or before is None:
                continue
            vel = (np.array(now[:2]) - np.array(before[:2])) / 0.1
            if np.hypot(*vel) < 0.3:
                continue
            course = np.array(now[:2]) + taus[:, None] * vel[None]
            s_o, d_o = self.route.project(course, ego.s - 5.0, ego.s + 90.0)
            half = ego.size[1] / 2 + min(o.size[:2]) / 2 + 0.5
            inside = (np.abs(d_o - np.array([self._ego_offset(s) for s in s_o])) < half) & (
                s_o - ego.s > ego.size[0] / 2
            )
            for k in np.flatnonzero(inside):
                reach = (s_o[k] - ego.s - ego.size[0] / 2 - o.size[0] / 2) / v_ego
                if abs(reach - taus[k]) < YIELD_WINDOW:
                    heading = float(np.interp(s_o[k], self.route.s, self.route.yaw))
                    if vel @ np.array([math.cos(heading), math.sin(heading)]) < 0 and d_o[0] > 0:
                        self.oncoming_threat = True  # coming over from the left: swerve (stopping does not avoid it)
                    else:
                        stops.append(float(s_o[k] - o.size[0] / 2 - 1.0))
                    break
        return stops

    def _plan_passing(self):
        """Change lane around a static blockage of the ego lane ahead when the other lane is clear; swerve half a
        lane to the right (and back) from an oncoming object coming over from the left."""
        ego = self.ego
        if (
            self.ego_offset is None
            and getattr(self, "oncoming_threat", False)
            and self._target_lane_clear(-LANE_WIDTH / 2)
        ):
            ramp = 2.0 * max(ego.v, 2.0)  # ~2 s to the side: lateral acceleration below 3 m/s^2
            self.ego_offset = (ego.s, ramp, -LANE_WIDTH / 2, ego.s + ramp + 25.0)
        if self.ego_offset is not None or not self.blockers:
            return
        s_b, d_b = self.route.project(np.array([b.xy for b in self.blockers]))
        ahead = s_b - ego.s
        near = (ahead > 0) & (ahead < max(60.0, 4.0 * ego.v + 15.0)) & (np.abs(d_b) < LANE_WIDTH / 2)
        if not near.any():
            return
        delta = self._lane_y(self._other_lane()) - self._lane_y(self.lane)
        if not self._target_lane_clear(delta):
            return
        ramp = 3.0 * (max(self.v_cruise, ego.v) + 1.0)
        self.ego_offset = (ego.s + max(0.0, float(ahead[near].min()) - ramp - 8.0), ramp, delta, None)

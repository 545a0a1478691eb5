% Physical safety axioms. Inputs are the encoder's integer facts (see
% nsjax/reasoning/facts.py: object/8 is split per slot into o_cat, o_dist,
% o_speed, o_head, o_pos, o_attr, o_ttc). Thresholds are #const values the
% engine sets from the `reasoning` config (k_<name>), at the facts' resolution:
% distances in m, TTC and headway in deciseconds.
% Every axiom derives fired(Name) and one acand(Name, Action, Speed, Type);
% caps derive cap(Name, Rank) and only lower a decision's speed.

hazard(S) :- in_path(S).
hazard(S) :- entering_path(S).

% The route action of the command (what a slow-down keeps: it lowers the
% speed without discarding the turn), and the give-way action (yield when
% going straight, the turn itself, slowly, when turning).
% Under `straight` the lane the ego drives may itself turn (the encoder's
% path_bends(Side), from the map): following it is the turn to that side.
no_command :- not command(left), not command(right), not command(straight).
lane_turn(turn_left) :- command(straight), path_bends(left).
lane_turn(turn_right) :- command(straight), path_bends(right), not path_bends(left).
lane_turns :- lane_turn(_).
route(keep_lane) :- command(straight), not lane_turns.
route(keep_lane) :- no_command.
route(turn_left) :- command(left).
route(turn_right) :- command(right).
route(A) :- lane_turn(A).
give_way(yield) :- route(keep_lane).
give_way(A) :- route(A), A != keep_lane.
standing :- current_speed(zero).

% A1 emergency braking: an object in or entering the path closes in under
% ttc_emergency (none, a constant, never compares below an integer), unless
% it is an oncoming vehicle that A1b evades.
fired(emergency_brake) :- hazard(S), o_ttc(S,T), T < k_ttc_emergency, not bypassed(S).
acand(emergency_brake, emergency_stop, zero, emergency) :- fired(emergency_brake).

% A1b evading an oncoming vehicle: braking alone does not avoid a vehicle that
% comes head-on into or in the path (it keeps coming when the ego stands, and the
% closing speed is both speeds), so under ttc_safety the ego nudges to the
% side on which a shift of up to evade_max passes it (the encoder's
% evadable) when that side's band is clear (right first), at its current
% speed: a shift needs forward motion, and caps do not bind an emergency.
oncoming(S) :- hazard(S), o_cat(S,vehicle), o_attr(S,moving), o_head(S,H), H >= 150.
oncoming(S) :- hazard(S), o_cat(S,vehicle), o_attr(S,moving), o_head(S,H), H <= -150.
evade(S,right) :- oncoming(S), o_ttc(S,T), T < k_ttc_safety, evadable(S,right), side_clear(right).
evade(S,left) :- oncoming(S), o_ttc(S,T), T < k_ttc_safety, evadable(S,left), side_clear(left), not evade(S,right).
evaded(S) :- evade(S,_).
bypassed(S) :- evaded(S).
evades(right) :- evade(_,right).
fired(evade_oncoming) :- evaded(S).
acand(evade_oncoming, nudge_right, current, emergency) :- evades(right).
acand(evade_oncoming, nudge_left, current, emergency) :- evade(_,left), not evades(right).

% A2 standstill gap: something in the path closer than min_gap: hold still.
fired(standstill_gap) :- in_path(S), o_dist(S,D), D < k_min_gap, not parked(S).
acand(standstill_gap, yield, zero, safety) :- fired(standstill_gap).

% A3 vulnerable road users in or entering the path within stopping distance:
% creep behind them, and stop when closer than vru_stop.
vru_hazard(S) :- hazard(S), o_cat(S,C), vru(C), within_stop(S).
fired(yield_vru) :- vru_hazard(S).
acand(yield_vru, A, creep, safety) :- fired(yield_vru), give_way(A).
fired(yield_vru_stop) :- vru_hazard(S), o_dist(S,D), D < k_vru_stop.
acand(yield_vru_stop, yield, zero, safety) :- fired(yield_vru_stop).

% A4 TTC warning: closing in under ttc_safety: slow down before it is an emergency (not
% for a vehicle that A1b evades: slowing down does not avoid it; nor does A5 follow it).
fired(ttc_warning) :- hazard(S), o_ttc(S,T), T < k_ttc_safety, not bypassed(S).
acand(ttc_warning, A, slow, safety) :- fired(ttc_warning), route(A).

% A5 safe following: time headway to a closing lead vehicle under headway_min
% (the encoder states a headway only while the ego gains on its lead).
fired(safe_following) :- lead(S), headway(H), H < k_headway_min, not bypassed(S).
acand(safe_following, A, slow, safety) :- fired(safe_following), route(A).

% A6a passing a parked vehicle: a stopped vehicle that reaches into the path by no more than a nudge
% (the encoder's passable: parked at the kerb or standing in the next lane; one queued in the ego's lane
% stands across it) on a side whose band is clear is passed as a static obstacle is (A7), not queued
% behind: A1, A2, A4, A5, A6 and A6b stand down for it.
parked(S) :- in_path(S), o_cat(S,vehicle), o_attr(S,stopped), passable(S,L), side_clear(L).
bypassed(S) :- parked(S).

% A6c changing lane round a blockage: a vehicle stopped in the path within reach (static_detect or the
% stopping distance, A7's near_path), facing the ego's way (its heading within one 30 deg step of the ego's,
% i.e. within 45 deg: an ego yawed 20-25 deg into its change still sees the car it passes as one stalled in
% the lane; one standing across the path is crossing traffic) and not passable by a nudge, or a lane closed
% by static obstacles that no nudge passes (A7's stop_for_obstacle), is left for a lane of the ego's
% direction beside it that is free (the encoder's left_lane_free / right_lane_free: a lane that runs the
% ego's way, empty from 10 m behind, further for a car closing in, to 30 m ahead, judged in the frame of the
% ego's lane: nsjax/reasoning/scene.py), at the current speed (left first, as passing is), instead of queueing or
% stopping: A1, A4, A5, A6, A6b and A7's stop stand down for what blocks the lane (A2 does not; a lane
% change the planner cannot make is checked and braked by its proposals). No lane beside free: A6 / A7.
stalled(S) :- near_path(S), o_cat(S,vehicle), o_attr(S,stopped), not parked(S), o_head(S,H), H >= -30, H <= 30.
lane_closed :- has_obstacle, side_blocked(left), side_blocked(right).
leaves_lane :- stalled(_).
leaves_lane :- lane_closed.
pass_by(left) :- leaves_lane, left_lane_free.
pass_by(right) :- leaves_lane, right_lane_free, not left_lane_free.
changes_lane :- pass_by(_).
overtaken(S) :- stalled(S), changes_lane.
overtaken(S) :- obstacle(S), lane_closed, changes_lane.
bypassed(S) :- overtaken(S).
fired(change_lane_round) :- changes_lane.
acand(change_lane_round, change_lane_left, current, safety) :- pass_by(left).
acand(change_lane_round, change_lane_right, current, safety) :- pass_by(right).

% A6 queueing behind a stopped vehicle in the path: approach at creep within
% the stopping distance, stop inside queue_gap.
stopped_vehicle(S) :- in_path(S), o_cat(S,vehicle), o_attr(S,stopped), not parked(S), not overtaken(S).
fired(queue_approach) :- stopped_vehicle(S), within_stop(S).
acand(queue_approach, A, creep, safety) :- fired(queue_approach), give_way(A).
fired(queue_stop) :- stopped_vehicle(S), o_dist(S,D), D < k_queue_gap.
acand(queue_stop, yield, zero, safety) :- fired(queue_stop).

% A6b standing still: a standing ego stays standing while a non-moving
% vehicle (a queue) or a vulnerable road user is in or entering its path
% within hold_distance; it moves off once the way is clear.
holds_ego(S) :- in_path(S), o_cat(S,vehicle), not o_attr(S,moving), o_dist(S,D), D < k_hold_distance, not bypassed(S).
holds_ego(S) :- hazard(S), o_cat(S,C), vru(C), o_dist(S,D), D < k_hold_distance.
fired(standstill_hold) :- standing, holds_ego(S).
acand(standstill_hold, yield, zero, safety) :- fired(standstill_hold).

% A7 static obstacles (barrier, cone, non-moving other) in the path within
% static_detect or the stopping distance: nudge around on a side where every
% such obstacle is passable and the side band is clear (left preferred),
% otherwise stop for it.
near_path(S) :- in_path(S), o_dist(S,D), D < k_static_detect.
near_path(S) :- in_path(S), within_stop(S).
obstacle(S) :- near_path(S), o_cat(S,C), static_cat(C), not o_attr(S,moving).
obstacle(S) :- near_path(S), parked(S).
has_obstacle :- obstacle(S).
side_blocked(L) :- obstacle(S), side(L), not passable(S,L).
side_blocked(L) :- has_obstacle, side(L), not side_clear(L).
fired(nudge_left) :- has_obstacle, not side_blocked(left).
acand(nudge_left, nudge_left, slow, safety) :- fired(nudge_left).
fired(nudge_right) :- has_obstacle, side_blocked(left), not side_blocked(right).
acand(nudge_right, nudge_right, slow, safety) :- fired(nudge_right).
fired(stop_for_obstacle) :- lane_closed, not changes_lane.
acand(stop_for_obstacle, yield, zero, safety) :- fired(stop_for_obstacle).

% A8 turning per command or along a lane that turns (route following is an efficiency matter). The
% turn is driven at `slow` (lateral acceleration v^2/R <= 3 m/s^2 on a
% ~7 m radius) when the corridor bends tighter than the ego can take at its
% speed (`sharp_curve`, from the map's lanes), else at the current speed (a
% bend the ego can take as it drives; without a map the corridor is the arc
% the ego's speed allows, and drivers take such turns at their speed). A
% creeping or standing ego keeps its speed (it does not drive off on the
% engine's word: it moves when the driver or the planner does).
crawling :- current_speed(zero).
crawling :- current_speed(creep).
turn_speed(slow) :- sharp_curve, not crawling.
% the current speed, by its class name when that is the turning class itself
turn_speed(slow) :- not sharp_curve, not speeding_up, current_speed(slow).
turn_speed(current) :- not sharp_curve, not speeding_up, not crawling, not current_speed(slow).
turn_speed(current) :- crawling, not departing.
% ... and through a bend it can take, one class up after a lead that pulls away (A9b) or while the ego
% itself speeds up from low speed (A11; a creeping ego that speeds up is moving off).
turn_speed(N) :- not sharp_curve, not crawling, speeding_up, current_speed(C), next_class(C,N).
turn_speed(N) :- crawling, departing, current_speed(C), next_class(C,N).
% A lane that turns under `straight` is driven at the speed a free road is (A9's cruise_speed): the sharp-curve
% slow-down is for the turns of the command.
route_speed(S) :- turn_speed(S), not lane_turns.
route_speed(S) :- cruise_speed(S), lane_turns.
fired(turn_left) :- route(turn_left).
acand(turn_left, turn_left, S, efficiency) :- fired(turn_left), route_speed(S).
fired(turn_right) :- route(turn_right).
acand(turn_right, turn_right, S, efficiency) :- fired(turn_right), route_speed(S).

% A9 cruise: straight on with nothing in the path within free_path: keep the
% current speed (bounded by the caps; no speed limits in the scene: the
% driver's own speed is the best estimate of the road's).
path_busy :- in_path(S), o_dist(S,D), D < k_free_path.
path_busy :- entering_path(S).
fired(cruise) :- command(straight), route(keep_lane), not path_busy.
cruise_speed(current) :- not departing.
cruise_speed(N) :- departing, current_speed(C), next_class(C,N).
acand(cruise, keep_lane, S, efficiency) :- fired(cruise), cruise_speed(S).

% A9b following a lead that pulls away (the encoder's `lead_pulling_away`:
% the lead moves along the corridor faster than the ego): speed up one speed
% class after it (at `fast` already: keep it), on the route; a standing or
% creeping ego does not drive off on this (see A8).
next_class(creep,slow). next_class(slow,normal). next_class(normal,fast). next_class(fast,current).
fired(follow_lead) :- lead_pulling_away, not crawling.
acand(follow_lead, A, N, efficiency) :- fired(follow_lead), route(A), current_speed(C), next_class(C,N).

% A11 the ego's own trend, from its acceleration measured over its timed past
% poses (the encoder's ego_accelerating / ego_braking / ego_stopping): a driver
% who speeds up from low speed (creep, slow) is moving off and keeps speeding
% up: cruise and turns go one class up (efficiency, as after a pulling-away
% lead). One braking into a stop stands within trend_stop_time, and one
% braking firmly slows down: caps at zero and at the class below the current
% one (a cap lowers a decision's speed and keeps its action, never raises it).
departing :- ego_accelerating, current_speed(C), low_class(C).
low_class(creep). low_class(slow).
speeding_up :- lead_pulling_away.
speeding_up :- departing.
cap(ego_stopping, 0) :- ego_stopping.
cap(ego_braking, R) :- ego_braking, not ego_stopping, current_speed(C), crank(C,R1), R = R1 - 1, R >= 1.

% A10 default: always available, never forbidden.
fired(default).
acand(default, keep_lane, current, comfort).

% Caps (legal / safety): they lower the decided speed, never veto a suggestion.
cap(speed_limit, R) :- limit_class(C), crank(C,R).
% vru_near: a pedestrian / cyclist in or entering the corridor within
% vru_near caps the speed at `slow` (one beside the corridor, not entering
% it, does not: drivers pass people on the pavement at their speed).
cap(vru_near, 2) :- hazard(S), o_cat(S,C), vru(C), o_dist(S,D), D < k_vru_near.
% occluded_kerb: a vehicle standing beside the corridor and into the ego's lane within the stopping
% distance (the encoder's occluding: double-parked, a van half on the kerb) hides whoever may step out in
% front of it: passed at `slow` (drive no faster than lets the ego stop within what it can see).
cap(occluded_kerb, 2) :- occluding(S).
% speed_hazard: a speed above the current one at which the hazard axioms would slow the ego down (the
% encoder's unsafe_speed(Class), A1 / A3 / A4 / A5 / A6 at that class's speed) is never decided: the
% speed is capped below the slowest such class, whichever tier suggests the faster one.
cap(speed_hazard, R - 1) :- unsafe_speed(C), crank(C,R).
fired(N) :- cap(N,_).
cap_tier(speed_limit, legal).
cap_tier(vru_near, safety).
cap_tier(occluded_kerb, safety).
cap_tier(speed_hazard, safety).
cap_tier(ego_stopping, efficiency).
cap_tier(ego_braking, efficiency).

% Vetoes: a lane change needs a free lane, a nudge a clear side band.
forbid(change_lane_left) :- not left_lane_free.
forbid(change_lane_right) :- not right_lane_free.
forbid(nudge_left) :- not side_clear(left).
forbid(nudge_right) :- not side_clear(right).

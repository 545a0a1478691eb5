% Arbitration order that is policy, not vocabulary: the caution order of
% actions (lower is more cautious), the ranks of the speed classes, sources.
caution(emergency_stop,0). caution(yield,1). caution(nudge_left,2). caution(nudge_right,3).
caution(keep_lane,4). caution(turn_left,5). caution(turn_right,6).
caution(change_lane_left,7). caution(change_lane_right,8).
crank(zero,0). crank(creep,1). crank(slow,2). crank(normal,3). crank(fast,4).
rank(S,R) :- crank(S,R).
% `current` ranks as the class the ego drives at now (normal when unknown).
has_current :- current_speed(C).
rank(current,R) :- has_current, R = #min{ R1 : current_speed(C), crank(C,R1) }.
rank(current,3) :- not has_current.
src(axiom,0). src(rule,1).
vru(pedestrian). vru(cyclist).
static_cat(barrier). static_cat(traffic_cone). static_cat(other).
side(left). side(right).
beside_or_ahead(front). beside_or_ahead(front_left). beside_or_ahead(front_right).
beside_or_ahead(left). beside_or_ahead(right).

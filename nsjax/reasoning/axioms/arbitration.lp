% Five-level categorical arbitration over the engine's rule pool (a
% parametrised program: copy k is grounded whenever new rules join the pool
% and selected by #external on(k)). Extracted rules only add candidates
% xs(G, Action, Speed, Type); rule G is switched on for a frame by
% #external use(G). Stratified lexicographic choice, level by level (no
% #min over large keys, which grounds quadratically):
%   1. tier: emergency > safety > legal > efficiency > comfort;
%   2. source: an axiom beats an extracted rule of the same tier
%      (extracted rules never outrank axioms);
%   3. caution: the action order of vocabulary.lp;
%   4. speed: the slower rank, then the lower speed code.
% Each level keeps the candidates with the least value among the previous
% level's survivors; the last level's value determines (Action, Speed). The
% default axiom is never forbidden, so every level is non-empty and exactly
% one final_decision(k, A, S) holds whenever on(k) does. Base and arbitration
% are stratified (negation only over inputs and lower strata; no constraints,
% choices or disjunction), so every input has exactly one answer set; the
% tests ask Clingo for a counterexample over all inputs at once and get none.
#external on(k).
c0(k,axiom,N,A,S,T) :- on(k), acand(N,A,S,T), not forbid(A).
c0(k,rule,R,A,S,T) :- on(k), xs(R,A,S,T), not forbid(A).
rblocked(k,R,A,S,T) :- on(k), xs(R,A,S,T), forbid(A).

v1(k,TR) :- c0(k,_,_,_,_,T), tier(T,TR).
x1(k,V) :- v1(k,V), v1(k,V2), V2 < V.
c1(k,Src,N,A,S,T) :- c0(k,Src,N,A,S,T), tier(T,V), v1(k,V), not x1(k,V).

v2(k,V) :- c1(k,Src,_,_,_,_), src(Src,V).
x2(k,V) :- v2(k,V), v2(k,V2), V2 < V.
c2(k,Src,N,A,S,T) :- c1(k,Src,N,A,S,T), src(Src,V), v2(k,V), not x2(k,V).

v3(k,V) :- c2(k,_,_,A,_,_), caution(A,V).
x3(k,V) :- v3(k,V), v3(k,V2), V2 < V.
c3(k,Src,N,A,S,T) :- c2(k,Src,N,A,S,T), caution(A,V), v3(k,V), not x3(k,V).

v4(k,R*10+SC) :- c3(k,_,_,_,S,_), rank(S,R), scode(S,SC).
x4(k,V) :- v4(k,V), v4(k,V2), V2 < V.
win(k,Src,N,A,S,T) :- c3(k,Src,N,A,S,T), rank(S,R), scode(S,SC), v4(k,R*10+SC), not x4(k,R*10+SC).

wspeed(k,A,S,T) :- win(k,_,_,A,S,T).
% An emergency winner is bound by eminlim, the allowance without the ego's own trend (arbitration_base.lp).
bound(k,M) :- wspeed(k,_,_,T), T != emergency, aminlim(M).
bound(k,M) :- wspeed(k,_,_,emergency), eminlim(M).
lowto(k,M) :- wspeed(k,_,S,_), rank(S,R), bound(k,M), M < R.
% a bound of zero stops the ego, also when `current` names the zero class (the ego still rolls)
lowto(k,0) :- wspeed(k,_,current,_), bound(k,0).
lowered(k) :- lowto(k,_).
lowered_by(k,N) :- lowto(k,R), alim(R,N).
final_decision(k,A,S) :- wspeed(k,A,S,_), not lowered(k).
final_decision(k,A,C) :- wspeed(k,A,_,_), lowto(k,R), crank(C,R).
final_tier(k,T) :- wspeed(k,_,_,T).

% Five-level categorical arbitration for one rule set k (a parametrised
% program, grounded once per distinct rule set; #external on(k) selects it).
% Order: tier (emergency > safety > legal > efficiency > comfort), then
% source (an axiom beats an extracted rule of the same tier: rules never
% outrank axioms), then caution (the action order below), then the slower
% speed, then the speed code. The key is a total order on (tier, source,
% action, speed), and the default is always a candidate, so exactly one
% final_decision(k, Action, Speed) exists whenever on(k) holds.
#external on(k).
cand(k,axiom,N,A,S,T) :- on(k), acand(N,A,S,T).
cand(k,rule,R,A,S,T) :- xs(k,R,A,S,T).
blocked(k,Src,N,A,S,T) :- cand(k,Src,N,A,S,T), forbid(A).
key(k,Src,N,A,S,T,TR*10000+SR*1000+AR*100+R*10+SC) :-
    cand(k,Src,N,A,S,T), not blocked(k,Src,N,A,S,T),
    tier(T,TR), src(Src,SR), caution(A,AR), rank(S,R), scode(S,SC).
best(k,M) :- on(k), M = #min{ K : key(k,_,_,_,_,_,K) }.
win(k,Src,N,A,S,T) :- best(k,M), key(k,Src,N,A,S,T,M).

% Speed allowance: caps, and every emergency/safety/legal axiom suggestion,
% bound the decided speed; a faster winner is lowered to the bound.
lim(k,R,N) :- on(k), cap(N,R).
lim(k,R,N) :- on(k), acand(N,_,S,T), tier(T,TR), TR <= 2, rank(S,R).
wrank(k,R) :- best(k,M), key(k,_,_,_,S,_,M), rank(S,R).
minlim(k,M) :- on(k), M = #min{ R : lim(k,R,_) }.
lowto(k,M) :- wrank(k,R), minlim(k,M), M < R.
lowered(k) :- lowto(k,_).
lowered_by(k,N) :- lowto(k,R), lim(k,R,N).
final_decision(k,A,S) :- best(k,M), key(k,_,_,A,S,_,M), not lowered(k).
final_decision(k,A,C) :- best(k,M), key(k,_,_,A,_,_,M), lowto(k,R), crank(C,R).
final_tier(k,T) :- best(k,M), key(k,_,_,_,_,T,M).

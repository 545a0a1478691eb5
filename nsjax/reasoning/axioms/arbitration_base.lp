% Arbitration, the part that depends only on the axioms (grounded once in
% the base): the speed allowance. Caps, and every emergency / safety / legal
% axiom suggestion, bound the decided speed; a faster winner is lowered to
% the bound (a cap lowers a suggestion, it never vetoes it).
ablocked(N,A,S,T) :- acand(N,A,S,T), forbid(A).
alim(R,N) :- cap(N,R).
alim(R,N) :- acand(N,_,S,T), tier(T,TR), TR <= 2, rank(S,R).
alim_rank(R) :- alim(R,_).
alim_above(R) :- alim_rank(R), alim_rank(R2), R2 < R.
aminlim(R) :- alim_rank(R), not alim_above(R).
% The allowance of an emergency manoeuvre (a stop, an evasion): the ego's own trend (efficiency-tier caps:
% it is braking into a stop) does not bind it; an evasion needs its speed to move sideways.
trend_cap(N) :- cap(N,_), cap_tier(N,efficiency).
elim(R,N) :- alim(R,N), not trend_cap(N).
elim_rank(R) :- elim(R,_).
elim_above(R) :- elim_rank(R), elim_rank(R2), R2 < R.
eminlim(R) :- elim_rank(R), not elim_above(R).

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

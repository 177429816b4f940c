"""Model to gains, no I/O: the fixed-point loop the board runs, its margins, the searches
(Ziegler–Nichols, SIMC/AMIGO rules, firefly) and the tuning problem that scores them."""

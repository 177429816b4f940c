"""The hard limits a gain set must meet on its model: the tuner never chooses a set that misses
one, and `host push` refuses (or, forced, warns about) a gains file whose set misses a margin.

Plain numbers, no numpy: a serial command reads them without importing the tuner.
"""

MAX_MS = 1.7  #: peak sensitivity max |1/(1+L)|
MIN_GAIN_MARGIN_DB = 6.0
MIN_PHASE_MARGIN_DEG = 30.0

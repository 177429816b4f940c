"""The tuning objectives by name, with what each scores and its unit (``r``: the step).

Plain data, no numpy: `host tune --help` lists them without importing the tuner.
"""

#: one step's error integral, normalised by the step (`host.tuning.metrics.StepMetrics`)
STEP = {
    "itae": "integral of t |e| dt / r (s^2)",
    "iae": "integral of |e| dt / r (s)",
    "ise": "integral of (e / r)^2 dt (s)",
    "itse": "integral of t (e / r)^2 dt (s^2)",
}

#: every objective `host.tuning.engine.Problem` takes: the ride and the step's
OBJECTIVES = {"ride": "step itae + hill weight x hill iae / (K |hill|) + noise weight x duty "
                      "noise std (s^2)", **STEP}

"""Studies built on the engine contract: engine comparison, simulation-based calibration, the
closed loop at scale.

* :mod:`~probgrasp.inference.studies.comparison` -- every engine against the dense-grid
  reference on one recorded sequence (offline) and driving the closed loop;
* :mod:`~probgrasp.inference.studies.calibration` -- simulation-based calibration (Talts et
  al. 2018) of one engine, with the rank-ECDF test;
* :mod:`~probgrasp.inference.studies.scale_study` -- the closed loop over many episodes and
  true-pose settings (``make study``).

They talk to engines only through :mod:`probgrasp.inference.contract`.
"""

__all__ = ["comparison", "calibration", "scale_study"]

"""Studies built on the engine contract: engine comparison, simulation-based calibration, the
closed loop at scale, model comparison, and sweeps of them.

* :mod:`~probgrasp.inference.studies.comparison` -- every engine against the dense-grid
  reference on one recorded sequence (offline; one unit: :func:`~.comparison.offline_unit`)
  and driving the closed loop;
* :mod:`~probgrasp.inference.studies.calibration` -- simulation-based calibration (Talts et
  al. 2018) of one engine, with the rank-ECDF test (one unit: a slice of replications,
  :func:`~.calibration.sbc_replications`);
* :mod:`~probgrasp.inference.studies.scale_study` -- the closed loop over many episodes and
  true-pose settings (``make study``; one unit: :func:`~.scale_study.run_episode_chunk`);
* :mod:`~probgrasp.inference.studies.model_comparison` -- models ranked by evidence and
  PSIS-LOO (one unit: :func:`~.model_comparison.fit_model`);
* :mod:`~probgrasp.inference.studies.sweep` -- a study over a grid of scenario settings, cut
  into those units, and the merge of their results (:mod:`probgrasp.sweep` runs it on Dask);
* :mod:`~probgrasp.inference.studies.common` -- what they share (engine arguments, i.i.d.
  draws, the compile clock).

The single-machine command and the sweep call the same unit function, so their numbers agree
at the same seed.  Studies talk to engines only through :mod:`probgrasp.inference.contract`.
"""

__all__ = ["comparison", "calibration", "scale_study", "model_comparison", "sweep", "common"]

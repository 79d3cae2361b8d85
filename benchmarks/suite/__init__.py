"""The benchmark suite's figure groups, one module each; ``benchmarks.run`` drives them.

``inputs``          the paper scenario and observations every group measures on, the accuracy yardstick
``contact``         contact distances per second, JAX vs NumPy
``pf``              one particle-filter update vs NumPy, its slope in N, the update to convergence
``episode``         the paper episode end to end, vs its own updates, and 1,000 episodes batched
``engines``         SMC / NUTS / PF-bayes per attempt and ESS/s at equal accuracy
``particles_lib``   the ``particles`` library's tempering SMC on the same likelihood, vs our SMC
``demo``            ``probgrasp demo`` as a process, cold and warm cache, vs its import floor
``table``           the printed tables
"""

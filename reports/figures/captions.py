"""What each figure shows and what to look for in it (the report prints these under it)."""

from __future__ import annotations

CAPTIONS = {
    "fig3_likelihoods": (
        "Paper Fig. 3. (a) Tactile model p(d | d*): density of a measured contact distance d "
        "around the simulated distance d*, read off the NumPyro tactile model. (b) Stability "
        "model P(S | G, O) along each axis of the gripper pose in the object frame (x red, y "
        "dashed green, theta blue, top axis in degrees). Look for: narrow y and theta bumps "
        "(a grasp must be centred and aligned), a wide x bump (x0 is hardly observable)."
    ),
    "fig4_particle_clouds": (
        "Paper Fig. 4 (a)-(c). Belief over the object pose before the first and after every "
        "attempt: posterior draws (green points, x0 vs y0), the orientation theta0 of 14 of "
        "them (blue ticks along the object's long axis), the true pose (black star) with the "
        "true rectangle (black outline) where the run knows it, and the grasp just made (red: "
        "closing axis through the gripper centre). Look for: the cloud shrinking onto the true "
        "pose; after the first grasp, two orientation clusters near +-15 degrees."
    ),
    "fig4d_planner": (
        "Paper Fig. 4 (d). Distribution of the expected stability P(S | G, O) over the "
        "planner's grasp particles (Alg. 2), one panel per planned attempt; the dashed line is "
        "the chosen grasp's P(S), the dotted line the stopping threshold. Look for: a clear best "
        "grasp above the threshold when the loop stopped."
    ),
    "stability_landscape": (
        "Expected stability P(S | G) = sum_i w_i P(S | G, O_i) over the planner's search space, "
        "one row per belief (after each attempt): left the (x, y) slice at the grasp's theta, "
        "right the (y, theta) slice at its x; the white cross is the next planned grasp (or, "
        "where the loop stopped, the grasp just made). Look for: a single clear peak (a "
        "confident belief) or several ridges (ambiguous orientation, after the first grasp)."
    ),
    "marginals_overlay": (
        "Marginal posterior of each pose coordinate after every attempt (one row per attempt), "
        "each engine's weighted particle histogram overlaid on the dense-grid reference "
        "posterior (thick black; probgrasp.inference.grid.grid_posterior of the saved "
        "observations) and the true pose (dashed vertical line) where the run knows it. "
        "Look for: engines that miss a theta0 mode or are much wider or narrower than the grid."
    ),
    "marginals_overlay_exact": (
        "Marginal posterior of each pose coordinate after every attempt (one row per attempt), "
        "each engine's weighted particle histogram overlaid on the draws of the exact engine "
        "(thick black) and the true pose (dashed vertical line) where the run knows it. "
        "Look for: engines that miss a mode or are much wider or narrower than the reference."
    ),
    "marginals_overlay_noref": (
        "Marginal posterior of each latent coordinate after every attempt (one row per attempt), "
        "each engine's weighted particle histogram and the true pose (dashed vertical line) "
        "where the run knows it. No dense-grid reference: the grid covers pose-only models "
        "(x0, y0, theta0) and this model has more latent sites. Look for: engines that "
        "disagree, or miss a mode."
    ),
    "ess_tempering": (
        "Left: health of each engine's belief after each attempt (minimum over replicates): "
        "for weighted particle sets the ESS before resampling (Kish ESS 1/sum(w^2) of the weights) "
        "(solid) and the number of distinct ancestors that survive resampling (dotted); for "
        "MCMC engines the arviz-stats bulk ESS (dashed); exact engines need none. Grey dotted "
        "line: the engine contract's collapse threshold (1% of the N particles, at least 20). "
        "Right: tempering schedule (inverse temperature per step) "
        "of every engine that records one, per attempt. Look for: ESS or ancestors collapsing "
        "to a few particles; tempering needing many small steps (a sharply informative "
        "measurement)."
    ),
    "ess": (
        "Health of each engine's belief after each attempt (minimum over replicates): for "
        "weighted particle sets the ESS before resampling (Kish ESS 1/sum(w^2) of the weights) "
        "(solid) and the number of distinct ancestors that survive resampling (dotted); for "
        "MCMC engines the arviz-stats bulk ESS (dashed); exact engines need none. Grey dotted "
        "line: the engine contract's collapse threshold (1% of the N particles, at least 20). "
        "No engine of this run records a tempering schedule. Look "
        "for: ESS or ancestors collapsing to a few particles."
    ),
    "trace": (
        "ArviZ trace plot of the posterior draws (one line per chain / replicate). Look for: "
        "chains that disagree (a stuck chain shows as a separate band or density)."
    ),
    "rank": (
        "ArviZ rank plot (fractional-rank ECDF differences per chain with simultaneous "
        "envelope). Look for: curves leaving the envelope (chains not mixing)."
    ),
    "pair": (
        "ArviZ pair plot of (x0, y0, theta0) posterior draws. Look for: correlations between "
        "y0 and theta0 and the two theta0 modes after the first grasp."
    ),
    "energy": (
        "ArviZ energy plot (NUTS): marginal energy vs energy transition distributions with "
        "BFMI per chain. Look for: a transition distribution much narrower than the marginal "
        "(BFMI < 0.3), meaning poor exploration."
    ),
}

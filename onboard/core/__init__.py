"""The DNMPC's math, sans IO (model, OCP, solver, ADMM, estimator); imports config only."""

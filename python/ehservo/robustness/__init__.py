"""Many plants on Dask: the Monte Carlo set (``plants``), running it (``runner``), what it says (``report``) and
tuning gains over it with Optuna (``tuning``). ``ehservo montecarlo``, ``ehservo tune`` and the robustness study
of ``ehservo study`` are built on these."""

"""Stand-in that makes scikit-sparse unimportable, put first on PYTHONPATH by bench/whole_job.py: the "default
install" variant (``pip install .`` without the fast extra, so the SuperLU path) measured in the same venv and
the same run as the CHOLMOD variant."""

raise ImportError("scikit-sparse hidden by bench/no_cholmod (the default-install variant of bench/whole_job.py)")

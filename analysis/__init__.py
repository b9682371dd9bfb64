"""The analyzer and the report: recorded runs beside what the theory predicted.

Reads recordings (:mod:`driftswarm.runtime.run_data`), uses the theory
(:mod:`driftswarm.theory`), writes JSON, text, PNG and Markdown.
"""

if __name__ != "driftswarm.analysis":  # the folder imported by its own name
    raise ImportError(f"import driftswarm.analysis.<module>, not {__name__}.<module>: the folder "
                      "analysis/ is the package driftswarm.analysis (pip install -e .)")

"""The analyzer and the report: recorded runs beside what the theory predicted.

Reads recordings (:mod:`driftswarm.runtime.recording`), uses the theory
(:mod:`driftswarm.theory`), writes JSON, text, PNG and Markdown.
"""

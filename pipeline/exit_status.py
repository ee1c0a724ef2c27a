"""Exit statuses of the ``d2hc`` commands: ``d2hc run`` returns all four (also in its help),
``d2hc status`` complete or incomplete, the dispatcher (``pipeline.cli``) usage and crash.
This module imports nothing, so that every command can read them without starting up."""

EXIT_COMPLETE, EXIT_CRASHED, EXIT_USAGE, EXIT_INCOMPLETE = 0, 1, 2, 3

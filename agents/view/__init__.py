"""``lftrack view``: a local web page that follows a run directory as it grows (or plays a finished one)."""

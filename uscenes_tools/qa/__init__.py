"""Dataset QA: the ``qa`` report (HTML + JSON), frame rendering and export to MCAP."""

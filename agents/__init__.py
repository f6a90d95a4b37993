"""``lftrack.agents``: the core algebra, the agent runtime, analysis and the command line."""

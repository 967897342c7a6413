"""The edges that turn bytes into the core's types and back: the MAVLink codec and links, model
artifacts and their loading, the telemetry log, command-line values.

It imports the core and nothing else of ours (``docs/architecture.md``).
"""

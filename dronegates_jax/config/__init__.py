"""What a run is asked to do: training presets, the course (scenario plus --set changes), --set parsing."""

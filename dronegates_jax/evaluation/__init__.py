"""Fresh-episode rollouts and their metrics, the speed sweep, the compiled evaluation programs,
the scripted flyer, and the data of the paper's Figures 4-9."""

"""Running a scene's cases: schedules, the stepping loop, the run format on disk."""

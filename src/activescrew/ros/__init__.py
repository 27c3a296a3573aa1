"""activescrew.ros."""

"""Reading input: TUM RGB-D folders and timestamp association."""

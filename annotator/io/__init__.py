"""Reading and writing the project's files: recordings, label folders, atomic writes."""

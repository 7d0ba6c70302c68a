"""The robustness suite: the library default against corruptions it was not tuned on (issue 32)."""

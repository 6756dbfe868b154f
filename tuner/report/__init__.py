"""report: renders a run folder (and the batch's pages) from stored data; never recomputes."""

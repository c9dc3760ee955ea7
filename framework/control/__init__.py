"""Controllers (the paper's Section 6): the flatness-based tracking controller and the NMPC baseline."""

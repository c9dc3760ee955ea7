"""flatres: learning flatness-preserving residual dynamics for pure-feedback systems.

Implements Yang, Welde, Matni, "Learning Flatness-Preserving Residuals for
Pure-Feedback Systems": lower-triangular residuals (Definition 1), the augmented
flat map (Theorem 3), the learning procedure (Section 5) and the experiments
(Section 6).
"""

__version__ = "0.1.0"

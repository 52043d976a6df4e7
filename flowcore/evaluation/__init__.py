"""Layer 4, evaluation: the paper's metrics (metrics), the learned retrieval evaluator (evaluator),
the generation / retargeting / editing evaluations (generation, retargeting, editing; what they
share in common, their settings in settings) and the independent judge fitted on real takes only
(judge).

May import base, motion, model and training (the data cache); never `renderer`.
"""

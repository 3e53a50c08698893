"""Reasoning, the paper's second part: manipulation relationships of ordered object pairs
(the OP2L relation head, its targets and loss, and the synthetic default's extra pair cues)."""

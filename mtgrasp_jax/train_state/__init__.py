"""What a checkpoint holds and how it is written and read, for training, the workdir reader
(``workdir.py``, ``inference.py``) and the authors' import alike: the train state and a fresh
one (``state.py``), the optimizer whose state it carries (``optimizer.py``), the orbax
checkpoints and the saved config (``checkpoint.py``). Below ``training/`` and ``weights/``,
above ``model/``."""

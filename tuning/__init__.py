"""Fine-tuning: the goal-sensitive corpus and LoRA adapters for llama.cpp.

    corpus.py       the corpus (`mldt corpus`): teacher plans kept only if they succeed; standard library only
    tune.py         LoRA training, GGUF export and verification (`mldt tune`; the [train] extra)
    checkpoints.py  the resumable training state in a run's work folder
    lora_gguf.py    writing a LoRA as a llama.cpp GGUF adapter
"""

"""``python -m stylespeaker.cli …``: the ``stylespeaker`` command without its console script.

This is also the one entry point of distributed training, through torchrun's ``-m``::

    torchrun --standalone --nproc_per_node 2 -m stylespeaker.cli train corpus/ -o runs/ddp
"""

from stylespeaker.cli.main import main

if __name__ == "__main__":
    main()

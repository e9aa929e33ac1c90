"""Every command line of the project, over the library (the top layer: nothing imports it).

    train.py, evaluate.py        train, evaluate          (the training loop, evaluation)
    predict.py                   predict                  (inference.predictor, .media)
    python -m distinajax.convert convert                  (interop: import, export, weights)
    python -m distinajax.sweep   sweep                    (training.sweep)
    python -m distinajax.data    data                     (data readers, splits, coverage)
    python -m distinajax.data.synthetic   synthetic       (the scene generator)

`common` defines the arguments they share (--config, --set, --workdir, --data, --checkpoint
and the runtime choices of distinajax.runtime), so each reads the same way everywhere.
"""

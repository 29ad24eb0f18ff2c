# Your own predictor (docs/own_predictor.md): a Predictor class of any importable module, e.g.
#   python train.py model=custom model._target_=examples.own_predictor.GaussianGRU regime=benign
# Its constructor gets the data's lengths and K below; add its own arguments with +model.<name>=<value>.
_target_: ???
hist_len: ${data.hist_len}
fut_len: ${data.fut_len}
num_samples: ${data.num_samples}

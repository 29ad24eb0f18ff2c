# Small LSTM encoder-decoder CVAE baseline (agent-centric, no map, no interaction).
_target_: models.lstm.LSTMPredictor
hist_len: ${data.hist_len}
fut_len: ${data.fut_len}
num_samples: ${data.num_samples}
hidden: 64
latent: 16
scale: 5.0
kl_weight: 1.0
variety_weight: 1.0

# AgentFormer DLow stage (the model the AdvDO paper attacks): frozen stage-1 predictor + Q-net.
# model.predictor_ckpt: Lightning checkpoint of a stage-1 run (train.py, model=agentformer[_small]).
_target_: models.dlow.AgentFormerDLow
predictor_ckpt: null
num_samples: ${data.num_samples}
qnet_mlp: [512, 256]
kl_weight: 0.1
kl_clip: 10.0
diversity_weight: 1.0
diversity_scale: 2.0
recon_weight: 5.0
# stage-1 architecture: null reads it from the checkpoint (its stored model_config); give it explicitly to
# rebuild a DLow checkpoint without the stage-1 file
predictor: null
# robust fine-tuning of the whole predictor: stage 1 trains with the Q-net (false: the Q-net alone)
finetune_predictor: false

# Runtime defaults shared by every experiment config.
log_config = dict(interval=50)
checkpoint = dict(interval=1, max_keep_ckpts=3, save_best=None)
randomness = dict(seed=0, deterministic=False)
custom_hooks = [dict(type="LearningCurveHook", interval=1)]
amp = dict(enabled=False, dtype="bfloat16")
model_wrapper_cfg = dict(find_unused_parameters=False)
env_cfg = dict(dist_backend=None)  # None: nccl on CUDA, gloo on CPU
load_from = None
load_cfg = dict(prefix_map=None, strict=False)
resume = False

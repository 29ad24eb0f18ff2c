hydra:
  run:
    dir: outputs/${task_name}/runs/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: benchmarks/results/robust_grid/agentformer_small_dlow_nuscenes_map_joint/sweep_clean_weight
    subdir: ${hydra.job.num}
  launcher:
    _target_: hydra._internal.core_plugins.basic_launcher.BasicLauncher
  sweeper:
    sampler:
      _target_: optuna.samplers.TPESampler
      seed: ${seed}
      consider_prior: true
      prior_weight: 1.0
      consider_magic_clip: true
      consider_endpoints: false
      n_startup_trials: 4
      n_ei_candidates: 24
      multivariate: false
      warn_independent_sampling: true
    _target_: hydra_plugins.hydra_optuna_sweeper.optuna_sweeper.OptunaSweeper
    direction: minimize
    storage: sqlite:///benchmarks/results/robust_grid/agentformer_small_dlow_nuscenes_map_joint/sweep_clean_weight/study.db
    study_name: clean_weight
    n_trials: 8
    n_jobs: 1
    max_failure_rate: 0.0
    search_space: null
    params:
      regime.clean_weight: interval(0.0, 0.8)
    custom_search_space: null
  help:
    app_name: ${hydra.job.name}
    header: '${hydra.help.app_name} is powered by Hydra.

      '
    footer: 'Powered by Hydra (https://hydra.cc)

      Use --hydra-help to view Hydra specific help

      '
    template: '${hydra.help.header}

      == Configuration groups ==

      Compose your configuration from those groups (group=option)


      $APP_CONFIG_GROUPS


      == Config ==

      Override anything in the config (foo.bar=value)


      $CONFIG


      ${hydra.help.footer}

      '
  hydra_help:
    template: 'Hydra (${hydra.runtime.version})

      See https://hydra.cc for more info.


      == Flags ==

      $FLAGS_HELP


      == Configuration groups ==

      Compose your configuration from those groups (For example, append hydra/job_logging=disabled
      to command line)


      $HYDRA_CONFIG_GROUPS


      Use ''--cfg hydra'' to Show the Hydra config.

      '
    hydra_help: ???
  hydra_logging:
    version: 1
    formatters:
      simple:
        format: '[%(asctime)s][HYDRA] %(message)s'
    handlers:
      console:
        class: logging.StreamHandler
        formatter: simple
        stream: ext://sys.stdout
    root:
      level: INFO
      handlers:
      - console
    loggers:
      logging_example:
        level: DEBUG
    disable_existing_loggers: false
  job_logging:
    version: 1
    formatters:
      simple:
        format: '[%(asctime)s][%(name)s][%(levelname)s] - %(message)s'
    handlers:
      console:
        class: logging.StreamHandler
        formatter: simple
        stream: ext://sys.stdout
      file:
        class: logging.FileHandler
        formatter: simple
        filename: ${hydra.runtime.output_dir}/${hydra.job.name}.log
    root:
      level: INFO
      handlers:
      - console
      - file
    disable_existing_loggers: false
  env: {}
  mode: MULTIRUN
  searchpath: []
  callbacks:
    sweep_summary:
      _target_: train.SweepSummary
    sweep_guard:
      _target_: train.SweepGuard
      option: optuna_clean_weight
      regime: trainers.regimes.Adversarial
      attack: null
  output_subdir: .hydra
  overrides:
    hydra:
    - hydra.sweep.dir=benchmarks/results/robust_grid/agentformer_small_dlow_nuscenes_map_joint/sweep_clean_weight
    - hydra.sweeper.storage=sqlite:///benchmarks/results/robust_grid/agentformer_small_dlow_nuscenes_map_joint/sweep_clean_weight/study.db
    - hydra.sweeper.study_name=clean_weight
    task:
    - regime.clean_weight=0.5721514930979356
    - victim=agentformer_small_dlow_nuscenes_map_joint
    - experiment=rob_ours_fast
    - hparams_search=optuna_clean_weight
    - data.max_train_records=960
    - regime.val_batches=4
    - logger=none
    - callbacks.progress_bar=null
  job:
    name: train
    chdir: false
    override_dirname: callbacks.progress_bar=null,data.max_train_records=960,experiment=rob_ours_fast,hparams_search=optuna_clean_weight,logger=none,regime.clean_weight=0.5721514930979356,regime.val_batches=4,victim=agentformer_small_dlow_nuscenes_map_joint
    id: '1'
    num: 1
    config_name: train
    env_set: {}
    env_copy: []
    config:
      override_dirname:
        kv_sep: '='
        item_sep: ','
        exclude_keys: []
  runtime:
    version: 1.3.8
    version_base: '1.3'
    cwd: /work/run
    config_sources:
    - path: hydra.conf
      schema: pkg
      provider: hydra
    - path: /work/run/conf
      schema: file
      provider: main
    - path: ''
      schema: structured
      provider: schema
    output_dir: /work/run/benchmarks/results/robust_grid/agentformer_small_dlow_nuscenes_map_joint/sweep_clean_weight/1
    choices:
      debug: null
      hparams_search: optuna_clean_weight
      experiment: rob_ours_fast
      victim: agentformer_small_dlow_nuscenes_map_joint
      paths: default
      logger: none
      callbacks: default
      trainer: default
      attack: advdo_opt_init
      regime: adversarial
      optim: adam
      model: agentformer_dlow
      data: nuscenes
      hydra/env: default
      hydra/callbacks: null
      hydra/job_logging: default
      hydra/hydra_logging: default
      hydra/hydra_help: default
      hydra/help: default
      hydra/sweeper: optuna
      hydra/sweeper/sampler: tpe
      hydra/launcher: basic
      hydra/output: default
  verbose: false

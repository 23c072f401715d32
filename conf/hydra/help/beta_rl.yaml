# `beta-rl --help`: what the tool is, examples, then Hydra's lists of the groups and the config.
# Selected in conf/config.yaml (`override hydra/help: beta_rl`); `--hydra-help` keeps Hydra's own.
app_name: beta-rl

header: |
  beta-rl: the Beta policy for bounded continuous control (Chou, Maturana & Scherer, ICML 2017).
  Trains the thesis' algorithms and PPO (the algo group below) with a Beta or Gaussian policy on
  classic control, MuJoCo or the off-road ATV task, one run or a sweep; logs, checkpoints and
  resumes (TorchRL + Hydra).

  Usage: beta-rl [-m] [GROUP=OPTION ...] [KEY=VALUE ...] [+KEY=VALUE ...]

  Examples:
    beta-rl                                             # Beta actor-critic on Pendulum
    beta-rl dist=gaussian env=mountaincar logger=csv    # another policy, task and logger
    beta-rl algo=trpo env=hopper total_frames=2000000   # TRPO (§4.2) on MuJoCo
    beta-rl algo=acer dist=beta env=atv replay_ratio=4  # ACER on the off-road task (§4.3)
    beta-rl resume=auto hydra.run.dir=runs/RUN          # continue a stopped run
    beta-rl -m dist=beta,gaussian seed=0,1,2            # a sweep, one job after another
    beta-rl -m hydra/launcher=joblib +experiment=fig4_1 # a paper figure's grid, in parallel
    beta-rl --cfg job algo=trpo                         # print the composed config

footer: |
  Exit codes: 0 done; 1 a sweep had failed jobs; 2 bad input (one line, nothing written);
  3 the run diverged; 130/143 stopped by SIGINT/SIGTERM (resume=auto continues).
  Hydra's own flags and groups: beta-rl --hydra-help

template: |
  ${hydra.help.header}
  == Configuration groups (GROUP=OPTION) ==
  $APP_CONFIG_GROUPS

  == Config (KEY=VALUE overrides a value; +KEY=VALUE adds one) ==
  $CONFIG
  ${hydra.help.footer}

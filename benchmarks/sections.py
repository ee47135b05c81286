"""RESULTS.md's sections: SECTIONS, each result file's title and the command that measures it, in the page's
order; STAND_INS, the paper's tables not measured at its protocol here and the section that stands in for each
(benchmarks/results.py renders them)."""

# the page's sections in order, a line each (a backslash goes on with the next): result name | title | the
# command that measures it
SECTIONS = {name: (title, command) for name, title, command in (line.split(" | ") for line in """\
table1_lasa | Table I: spherical LASA | python -m benchmarks.lasa_table
table2_pusht | Table II: spherical Push-T | python -m benchmarks.pusht_table
pusht_budget | Push-T against the training budget | python -m benchmarks.pusht_budget
pusht_ablation | Push-T: what moves RMF's one-NFE entries | python -m benchmarks.pusht_ablation
table3_kitchen | Table III: Franka Kitchen | python -m benchmarks.kitchen_table
kitchen_budget | Franka Kitchen against the training budget | python -m benchmarks.kitchen_budget
kitchen_labels | Kitchen: pose labels of joint-space demonstrations, replayed | python -m benchmarks.kitchen_labels \
--expert 40 --labels setpoint-step next
table4_toolhang | Table IV: Robomimic Tool Hang | python -m benchmarks.robomimic_table --task toolhang
toolhang_budget | Tool Hang against the training budget | python -m benchmarks.robomimic_budget --task toolhang
toolhang_demos | Tool Hang: how many demonstrations | python -m benchmarks.robomimic_demos --task toolhang --data \
data/toolhang_expert_50.hdf5 data/toolhang_expert.hdf5
toolhang_failures | Tool Hang: where the policies fail | python -m benchmarks.toolhang_failures --runs \
runs/toolhang_budget/rmfp-v-e24-seed0
table5_transport | Table V: Robomimic Transport | python -m benchmarks.robomimic_table --task transport
transport_budget | Transport against the training budget | python -m benchmarks.robomimic_budget --task transport
lift | Robomimic Lift (not in the paper: the pipeline learns) | python -m benchmarks.robomimic_table --task lift
can | Robomimic Can (not in the paper: the pipeline learns) | python -m benchmarks.robomimic_table --task can
lasa_recipes | Beyond the paper: one step sooner, the training recipes on LASA | python -m benchmarks.lasa_recipes
table1_lasa_fast | Beyond the paper: one step sooner, Table I under --recipe fast | python -m benchmarks.lasa_table \
--methods rmfp-v --recipe fast
table2_pusht_fast | Beyond the paper: one step sooner, Table II under --recipe fast | python -m benchmarks.pusht_table \
--methods rmfp-v --recipe fast --seeds 0 1 2 --episodes-extra 500
pusht_budget_fast | Beyond the paper: one step sooner, Push-T against the training budget under --recipe fast | \
python -m benchmarks.pusht_budget --methods rmfp-v --epochs 30 60 --recipe fast
table3_kitchen_fast | Beyond the paper: one step sooner, Table III under --recipe fast | python -m \
benchmarks.kitchen_table --methods rmfp-v --recipe fast
consistency | Beyond the paper: one step sooner, the one jump against K jumps | python -m benchmarks.consistency \
--runs runs/lasa_table/WShape-rmfp-v-seed0 runs/lasa_table/WShape-rmfp-v-fast-seed0 runs/lasa_table/WShape-rmfp-x1-seed0 \
runs/pusht_table/rmfp-v-seed0 runs/pusht_table/rmfp-v-fast-seed0 runs/pusht_budget/rmfp-v-e60-seed0 \
runs/pusht_budget/rmfp-v-fast-e60-seed0
latency | Speed: one chunk's latency | python -m benchmarks.latency
train_step | Speed: one training step | python -m benchmarks.train_step
train_step_recipes | Speed: the training recipes' steps | python -m benchmarks.train_step --name train_step_recipes \
--arms rmfp-x1:legs4
eval_workers | Speed: evaluation in worker processes | python -m benchmarks.eval_workers
eval_workers_kitchen | Speed: Kitchen's evaluation in worker processes | python -m benchmarks.eval_workers --task \
kitchen --episodes 50
""".splitlines())}


# the paper's tables not measured at its protocol here: the section that stands in for each, and why
STAND_INS = {
    "table4_toolhang": ("toolhang_budget", "the paper's budget costs about 54 CPU hours here (its steps and 800 "
                        "rollouts at the costs measured in `git show ae17340:RESULTS.md`), and the one-step issue's "
                        "Tool Hang runs under both recipes, which will write it, are not made yet"),
    "table5_transport": ("transport_budget", "the paper's policies see cameras, whose budget costs about 1,470 CPU "
                         "hours here (software rendering of four cameras and the image encoder's steps, measured in "
                         "`git show ae17340:RESULTS.md`); ours see the state"),
}

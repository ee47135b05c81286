"""The scripted experts that record each benchmark's offline demonstrations (the human files cannot be had
offline), one module per benchmark, each run as python -m envs.experts.X:

    pusht.py              Push-T: a pushing controller on the block's pose error
    kitchen.py            Franka Kitchen: the subtasks in many orders through the pose controller
    robomimic.py          Lift, Can, Tool Hang and Transport: records robomimic-layout hdf5 files
    robomimic_scripts.py  the Panda arm's pose reading and the Tool Hang and Transport scripts
    robomimic_pick.py     the Lift and Can scripts

A task records its default demonstrations with its expert on first use (envs.Task.expert).
"""

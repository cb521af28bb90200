"""Running a job's independent pieces on this machine's cores or on a Ray cluster.

``tasks`` (one function over many items, on a process pool or as Ray tasks), ``ray_runtime``
(connecting to Ray, or starting a local instance, and the message when it is missing),
``vec_env`` (Stable-Baselines3's vector env with its environments in Ray actors) and
``scaling`` (the figures of the scaling page).
"""

mode: motion
every_n: 10
min_translation_m: 0.3
min_rotation_deg: 15.0

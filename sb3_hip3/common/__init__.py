"""Small pure pieces shared by every part of the package; nothing here imports the rest of ``sb3_hip3``."""

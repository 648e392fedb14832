"""Training the DRKF networks: ``data`` makes homography-augmented pairs from real photos,
``teacher`` and ``distill_data`` the stored MOFA teacher over a pretrained peer and its targets
warped into those pairs, ``losses`` L_ori and L_dis, ``loop`` the resumable training stages,
``validate`` the quick held-out metric."""

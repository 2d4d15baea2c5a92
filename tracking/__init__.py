"""Multi-camera silhouette tracking of a statbody body: pose and shape per frame (``statbody track``)."""

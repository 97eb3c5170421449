"""The labelling app's routes, one router per audience: pages (browsers), the annotator API, the admin API."""

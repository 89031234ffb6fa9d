"""stylespeaker.cli"""

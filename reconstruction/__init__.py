"""stylespeaker.reconstruction"""

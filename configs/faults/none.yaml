name: none
items: []

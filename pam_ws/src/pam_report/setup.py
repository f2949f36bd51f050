from setuptools import find_packages, setup

package_name = "pam_report"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="pam_ws maintainers",
    maintainer_email="maintainers@pam-ws.invalid",
    description="Seeing what the stack does: the paper's figures and an HTML report from an experiment's "
                "summary.json and traces; recording every topic to a rosbag2 MCAP bag and reading it back.",
    license="Apache-2.0",
    entry_points={"console_scripts": [
        "pam_report = pam_report.cli:main",
        "pam_record = pam_report.record:main",
        "pam_bag_info = pam_report.bag:info_main",
    ]},
)
